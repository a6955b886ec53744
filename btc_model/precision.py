"""Mixed precision from the config's `precision`: the autocast context of the forwards and the gradient scaler
of the training step. Both apply on CUDA devices only; on any other device the switch is ignored, so CPU
results stay bitwise those of fp32."""

from __future__ import annotations

import contextlib
import dataclasses

import torch

DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def _on_cuda(device: str | torch.device) -> bool:
    return torch.device(device).type == "cuda"


def autocast(precision: str, device: str | torch.device) -> contextlib.AbstractContextManager:
    """torch.autocast in the precision's dtype on a CUDA device; a null context for fp32 or off CUDA."""
    if precision == "fp32" or not _on_cuda(device):
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda", dtype=DTYPES[precision])


def grad_scaler(precision: str, device: str | torch.device) -> torch.amp.GradScaler:
    """A GradScaler enabled for fp16 on CUDA only: fp16's narrow exponent range lets small gradients underflow
    to zero unless the loss is scaled up first; bf16 has fp32's range. Disabled, it passes the loss and the
    step through unchanged."""
    return torch.amp.GradScaler("cuda", enabled=precision == "fp16" and _on_cuda(device))


def _float_fields(obj):
    """A copy of the dataclass `obj` with its floating-point tensor fields in float32 (the same tensors when
    they already are)."""
    return dataclasses.replace(obj, **{f.name: value.float() for f in dataclasses.fields(obj)
                                       if isinstance(value := getattr(obj, f.name), torch.Tensor)
                                       and value.is_floating_point()})


def float_outputs(output):
    """A DetectorOutput with its proposals and ROI outputs in float32, as box decoding, NMS and IoU take them:
    under autocast the heads give half precision, and bf16's 8 significant bits resolve a box centre 30 m out
    only to 0.125 m. (The RPN already decodes its proposals in at least float32; this also covers the ROI
    head's outputs.)"""
    roi = None if output.roi is None else _float_fields(output.roi)
    return dataclasses.replace(output, proposals=[_float_fields(p) for p in output.proposals], roi=roi)
