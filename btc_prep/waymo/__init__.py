"""Waymo Open Dataset v2 (Parquet) without TensorFlow: reader, synthetic v2 roots, difficulty rules.

Frames and units: docs/waymo.md.
"""
