"""spconv interop: checkpoint weight conversion (always available) and an optional spconv 2.x GPU backend.

Nothing here imports spconv at module import time; the package never requires it.
Weight layouts: ours and spconv 1.x = (kz, ky, kx, Cin, Cout); spconv 2.x = (Cout, kz, ky, kx, Cin).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping

import torch
from torch import nn

from .tensor import SparseTensor


def weight_from_spconv1(weight: torch.Tensor) -> torch.Tensor:
    """spconv 1.x (kz, ky, kx, Cin, Cout) -> ours: the same layout."""
    _check_5d(weight)
    return weight.contiguous()


def weight_to_spconv1(weight: torch.Tensor) -> torch.Tensor:
    _check_5d(weight)
    return weight.contiguous()


def weight_from_spconv2(weight: torch.Tensor) -> torch.Tensor:
    """spconv 2.x (Cout, kz, ky, kx, Cin) -> ours (kz, ky, kx, Cin, Cout)."""
    _check_5d(weight)
    return weight.permute(1, 2, 3, 4, 0).contiguous()


def weight_to_spconv2(weight: torch.Tensor) -> torch.Tensor:
    """ours (kz, ky, kx, Cin, Cout) -> spconv 2.x (Cout, kz, ky, kx, Cin)."""
    _check_5d(weight)
    return weight.permute(4, 0, 1, 2, 3).contiguous()


def _check_5d(weight: torch.Tensor) -> None:
    if weight.dim() != 5:
        raise ValueError(f"sparse conv weights are 5-D, got shape {tuple(weight.shape)}")


def convert_spconv_state_dict(
    state_dict: Mapping[str, torch.Tensor], model: nn.Module, spconv_version: int
) -> dict[str, torch.Tensor]:
    """Copy of a spconv-model state dict with the weights of `model`'s sparse convs in our layout.

    The model decides which entries are sparse-conv weights (dense Conv3d weights are 5-D too). Each converted
    weight must come out with the shape the model's parameter has.
    """
    from .conv import _SparseConvBase

    if spconv_version not in (1, 2):
        raise ValueError(f"spconv_version must be 1 or 2, got {spconv_version}")
    convert = weight_from_spconv1 if spconv_version == 1 else weight_from_spconv2
    out = dict(state_dict)
    for name, module in model.named_modules():
        if not isinstance(module, _SparseConvBase):
            continue
        key = f"{name}.weight" if name else "weight"
        if key not in state_dict:
            raise KeyError(f"state dict has no entry {key!r} for sparse conv {name!r}")
        converted = convert(state_dict[key])
        if converted.shape != module.weight.shape:
            raise ValueError(f"{key}: spconv {spconv_version}.x weight {tuple(state_dict[key].shape)} converts to "
                             f"{tuple(converted.shape)}, the model expects {tuple(module.weight.shape)}")
        out[key] = converted
    return out


def spconv_importable() -> bool:
    return importlib.util.find_spec("spconv") is not None


def spconv_available() -> bool:
    """True when spconv is importable and torch has CUDA: the only setting where it serves as a backend."""
    return torch.cuda.is_available() and spconv_importable()


def require_spconv() -> None:
    if not spconv_importable():
        raise ImportError("backend='spconv' needs spconv 2.x (e.g. pip install spconv-cu121); "
                          "backend='torch' needs nothing")


def _make_spconv_module(layer: nn.Module) -> nn.Module:
    import spconv.pytorch as sp

    from .conv import SparseConv3d, SparseConvTranspose3d, SparseInverseConv3d, SubMConv3d

    args = (layer.in_channels, layer.out_channels, layer.kernel_size)
    if isinstance(layer, SubMConv3d):
        mod = sp.SubMConv3d(*args, stride=1, padding=layer.padding, bias=False, indice_key=layer.indice_key)
    elif isinstance(layer, SparseConv3d):
        mod = sp.SparseConv3d(*args, stride=layer.stride, padding=layer.padding, bias=False,
                              indice_key=layer.indice_key)
    elif isinstance(layer, SparseConvTranspose3d):
        if layer.output_padding != (0, 0, 0):  # spconv 2.x's SparseConvTranspose3d takes no output_padding
            raise NotImplementedError("backend='spconv' supports SparseConvTranspose3d with output_padding 0 only")
        mod = sp.SparseConvTranspose3d(*args, stride=layer.stride, padding=layer.padding, bias=False,
                                       indice_key=layer.indice_key)
    elif isinstance(layer, SparseInverseConv3d):
        mod = sp.SparseInverseConv3d(*args, indice_key=layer.indice_key, bias=False)
    else:
        raise TypeError(f"no spconv counterpart for {type(layer).__name__}")
    # The spconv module borrows our parameter (converted per call), so training updates one weight.
    del mod.weight
    return mod


def spconv_forward(layer: nn.Module, x: SparseTensor) -> SparseTensor:
    """Run one of our conv layers through spconv 2.x with the layer's own weight and bias.

    spconv's index structures are stored in the tensor's shared indice_dict under the same keys, so its
    subm-key and inverse-conv reuse work as in spconv. spconv 2.x refuses to reuse a regular conv's key, and
    its output site order is its own (not our canonical order).
    """
    import spconv.pytorch as sp

    mod = layer.__dict__.get("_spconv_module")
    if mod is None:
        mod = _make_spconv_module(layer)
        layer.__dict__["_spconv_module"] = mod  # kept out of _modules: not part of state_dict
    mod.to(x.features.device)
    mod.weight = weight_to_spconv2(layer.weight)
    src = sp.SparseConvTensor(x.features, x.indices.int().contiguous(), list(x.spatial_shape), x.batch_size,
                              indice_dict=x.indice_dict)
    out = mod(src)
    x.indice_dict.update(out.indice_dict)
    feats = out.features if layer.bias is None else out.features + layer.bias
    return SparseTensor(feats, out.indices, tuple(out.spatial_shape), x.batch_size, x.indice_dict)
