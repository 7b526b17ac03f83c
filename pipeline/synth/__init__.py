"""Procedural street-scene renderer standing in for CARLA (and for Daimler-layout rigs)."""
