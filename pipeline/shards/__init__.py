"""Stored data: deterministic webdataset shards, parquet indexes, the manifest (DESIGN.md, "Stored data")."""
