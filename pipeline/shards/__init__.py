"""Stored data: deterministic webdataset shards, parquet indexes, the manifest (docs/shards.md)."""
