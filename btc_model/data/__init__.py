"""Detector data pipeline: scenes from the Parquet tables, augmentations, voxelization, batching."""
