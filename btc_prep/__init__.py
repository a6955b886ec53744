"""Offline data preparation for BtcDet (numpy / numba / scipy / pyarrow; never imports torch)."""

__version__ = "0.1.0"
