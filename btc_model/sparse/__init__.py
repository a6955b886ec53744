"""Sparse 3-D convolution in pure torch (CPU and GPU); spconv 2.x optional on GPU. See docs/sparse.md."""

from .conv import (
    SparseConv3d,
    SparseConvTranspose3d,
    SparseInverseConv3d,
    SparseModule,
    SparseSequential,
    SubMConv3d,
    pair_conv,
)
from .norm import bn_relu
from .pool import SparseMaxPool3d
from .rulebook import Rulebook, build_conv, build_subm, build_transpose, conv_output_shape, transpose_output_shape
from .spconv_compat import (
    convert_spconv_state_dict,
    spconv_available,
    weight_from_spconv1,
    weight_from_spconv2,
    weight_to_spconv1,
    weight_to_spconv2,
)
from .tensor import SparseTensor, cat_features, decode_keys, flat_keys

__all__ = [
    "Rulebook", "SparseConv3d", "SparseConvTranspose3d", "SparseInverseConv3d", "SparseMaxPool3d", "SparseModule",
    "SparseSequential", "SparseTensor", "SubMConv3d", "bn_relu", "build_conv", "build_subm", "build_transpose",
    "cat_features", "conv_output_shape", "convert_spconv_state_dict", "decode_keys", "flat_keys", "pair_conv",
    "spconv_available", "transpose_output_shape", "weight_from_spconv1", "weight_from_spconv2", "weight_to_spconv1", "weight_to_spconv2",
]
