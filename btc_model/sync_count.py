"""Counts the host-device synchronisations a run would force on a GPU, from a run on CPU tensors.

A GPU runs queued kernels while Python goes on queueing; an op whose result the host needs (a value, or the
size of a data-dependent output), or a copy between host and device memory, waits until the queue has
drained, and the GPU idles until Python queues the next kernel. `SyncCounter` counts such ops by name (and by
the btc_model line that called them) while it is entered.

The rule that makes a CPU run count what CUDA would: every tensor stands for a device tensor, except host
tensors, which are the results of
  - a torch factory (torch.tensor, as_tensor, zeros, arange, ...) called without a device, torch.from_numpy,
    and the scalars Python indexing wraps (aten.lift_fresh);
  - .cpu() and .to("cpu") (the string: a torch.device argument is taken to be the run's device, as model
    code passes x.device);
  - an op whose tensor inputs are all host tensors.
A copy to the host returns a clone on CPU, so the device tensor it came from stays a device tensor. Counted,
for device tensors:
  - value reads: aten._local_scalar_dense (.item(), bool(), int(), float()), aten.equal, aten.allclose,
    masked_fill with a 0-dim device value (CUDA reads it back), .tolist(), .numpy() (which CUDA refuses
    without a .cpu() first);
  - data-dependent output sizes: nonzero, every unique variant, masked_select, index with a bool mask,
    index_put with a bool mask (except a 1-element host value: CUDA takes the masked_fill path then, which is
    what `x[mask] = 0.5` becomes), repeat_interleave without output_size, bincount;
  - copies: .cpu() / .to("cpu"), .to(device) / .cuda() of a host tensor, torch.tensor and as_tensor of
    Python or numpy data given a device, Tensor.new_tensor, a host index tensor (a Python list, say) indexing
    a device tensor (CUDA copies it over first), and copy_ between a host and a device tensor. Only a
    non_blocking copy from or to pinned memory, which a CPU run has none of, goes uncounted: from pageable
    memory the driver may wait.
Ops that run in helper threads escape the (thread-local) modes, and the CPU engine has numba paths with no
CUDA counterpart: `gpu_paths()` switches both off, so the counted run takes the ops a CUDA run takes.
"""

from __future__ import annotations

import contextlib
import functools
import traceback
import weakref
from collections import Counter
from pathlib import Path
from unittest import mock

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

_PACKAGE = Path(__file__).resolve().parent

_FACTORIES = {torch.tensor, torch.as_tensor, torch.asarray, torch.zeros, torch.ones, torch.empty, torch.full,
              torch.arange, torch.linspace, torch.logspace, torch.eye, torch.rand, torch.randn, torch.randint,
              torch.randperm, torch.scalar_tensor, torch.empty_strided, torch.tril_indices, torch.triu_indices}
_FROM_DATA = {torch.tensor, torch.as_tensor, torch.asarray}  # host data in, a host -> device copy with a device

aten = torch.ops.aten
_VALUE_READS = {aten._local_scalar_dense.default: "item", aten.equal.default: "equal",
                aten.allclose.default: "allclose"}
_SIZE_FROM_DATA = {aten.nonzero.default: "nonzero", aten.masked_select.default: "masked_select",
                   aten._unique.default: "unique", aten._unique2.default: "unique", aten.unique_dim.default: "unique",
                   aten.unique_consecutive.default: "unique", aten.unique_dim_consecutive.default: "unique",
                   aten.bincount.default: "bincount"}
_INDEX_PUT = {aten.index_put.default, aten.index_put_.default, aten._index_put_impl_.default}
_MASKED_FILL = {aten.masked_fill.Tensor, aten.masked_fill_.Tensor}


class _Tensors:
    """A set of live tensors by identity (tensor == is elementwise, so no set or WeakSet of them)."""

    def __init__(self) -> None:
        self._refs: dict[int, weakref.ref] = {}

    def add(self, t: torch.Tensor) -> None:
        key = id(t)
        self._refs[key] = weakref.ref(t, lambda _, key=key: self._refs.pop(key, None))

    def discard(self, t: torch.Tensor) -> None:
        if t in self:
            del self._refs[id(t)]

    def __contains__(self, t: torch.Tensor) -> bool:
        ref = self._refs.get(id(t))
        return ref is not None and ref() is t


def _tensors(*trees) -> list[torch.Tensor]:
    return [x for x in tree_flatten(trees)[0] if isinstance(x, torch.Tensor)]


def _target_device(args: tuple, kwargs: dict) -> str | None:
    """Where Tensor.to(*args, **kwargs) sends the tensor: "host", "device" or None (the same place)."""
    for value in (kwargs.get("device"), *args[1:]):
        if isinstance(value, str):
            return "host" if value.startswith("cpu") else "device"
        if isinstance(value, torch.device):
            return "device"
    other = kwargs.get("other", next((a for a in args[1:] if isinstance(a, torch.Tensor)), None))
    return None if other is None else "other"


class SyncCounter(TorchDispatchMode):
    """`with SyncCounter() as c: ...` counts the syncs of the enclosed code (module docstring) in c.counts
    ({op: n}) and c.sites ({(op, "file.py:line"): n}, the innermost btc_model frame that called it)."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[str] = Counter()
        self.sites: Counter[tuple[str, str]] = Counter()
        self._host = _Tensors()
        self._functions = _HostCalls(self)
        self._from_numpy = mock.patch.object(torch, "from_numpy", self._host_from_numpy)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def is_host(self, t: torch.Tensor) -> bool:
        return t in self._host

    def mark_host(self, t: torch.Tensor) -> torch.Tensor:
        self._host.add(t)
        return t

    def mark_device(self, t: torch.Tensor) -> torch.Tensor:
        self._host.discard(t)
        return t

    def count(self, op: str) -> None:
        self.counts[op] += 1
        site = next((f"{name}:{f.lineno}" for f in reversed(traceback.extract_stack()[:-1])
                     if (name := _package_file(f.filename)) is not None), "?")
        self.sites[op, site] += 1

    def _host_from_numpy(self, array):
        return self.mark_host(_ORIGINAL_FROM_NUMPY(array))

    def __enter__(self):
        self._from_numpy.__enter__()
        self._functions.__enter__()
        return super().__enter__()

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            self._functions.__exit__(*exc)
            self._from_numpy.__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        inputs = _tensors(args, kwargs)
        on_device = [t for t in inputs if not self.is_host(t)]
        op = self._sync(func, args, kwargs, on_device, inputs)
        if op is not None:
            self.count(op)
        out = func(*args, **kwargs)
        if func is aten.lift_fresh.default or (inputs and not on_device):
            for t in _tensors(out):
                self.mark_host(t)
        return out

    def _sync(self, func, args, kwargs, on_device, inputs) -> str | None:
        if not on_device:
            return None
        if func in _VALUE_READS:
            return _VALUE_READS[func]
        if func in _SIZE_FROM_DATA:
            return _SIZE_FROM_DATA[func]
        if func is aten.repeat_interleave.Tensor:
            return "repeat_interleave" if kwargs.get("output_size") is None else None
        if func is aten.index.Tensor or func in _INDEX_PUT:
            indices = [i for i in args[1] if i is not None]
            if not self.is_host(args[0]) and any(self.is_host(i) and i.dim() > 0 for i in indices):
                return "copy to device"  # CUDA moves a host index tensor to the device first
            if not any(_is_mask(i) for i in indices):
                return None
            if func is aten.index.Tensor:
                return "index (bool mask)"
            values = args[2]
            return None if values.numel() == 1 and self.is_host(values) else "index_put (bool mask)"
        if func in _MASKED_FILL:
            return "masked_fill (device value)" if not self.is_host(args[2]) else None
        if func is aten.copy_.default:
            dst, src = args[0], args[1]
            if self.is_host(dst) != self.is_host(src) and not _pinned_async(kwargs, dst, src):
                return "copy to host" if self.is_host(dst) else "copy to device"
        return None


_ORIGINAL_FROM_NUMPY = torch.from_numpy


@functools.cache
def _package_file(filename: str) -> str | None:
    """btc_model/x.py for a file of the package other than this one, else None."""
    path = Path(filename).resolve()
    if not path.is_relative_to(_PACKAGE) or path == Path(__file__).resolve():
        return None
    return str(path.relative_to(_PACKAGE.parent))


def _pinned_async(kwargs: dict, *tensors: torch.Tensor) -> bool:
    return bool(kwargs.get("non_blocking", False)) and any(t.is_pinned() for t in tensors)


def _is_mask(index) -> bool:
    return isinstance(index, torch.Tensor) and index.dtype in (torch.bool, torch.uint8)


class _HostCalls(TorchFunctionMode):
    """The Python-level half of SyncCounter: host tensors made by factories, and the copies between host and
    device that a CPU run does not dispatch (a CPU tensor's .cpu() is itself)."""

    def __init__(self, counter: SyncCounter) -> None:
        super().__init__()
        self.counter = counter

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        c = self.counter
        name = getattr(func, "__name__", "")
        self_tensor = args[0] if args and isinstance(args[0], torch.Tensor) else None
        if func in _FACTORIES:
            data = args[0] if args else kwargs.get("data")
            if func in _FROM_DATA and isinstance(data, torch.Tensor):
                return func(*args, **kwargs)
            out = func(*args, **kwargs)
            device = kwargs.get("device")
            if device is None or (isinstance(device, str) and device.startswith("cpu")):
                return c.mark_host(out)
            if func in _FROM_DATA:
                c.count("copy to device")
            return c.mark_device(out)  # its aten.lift_fresh marked it as fresh host data
        if self_tensor is None or name not in ("cpu", "to", "cuda", "tolist", "numpy", "new_tensor"):
            return func(*args, **kwargs)
        host = c.is_host(self_tensor)
        if name == "new_tensor":
            out = func(*args, **kwargs)
            if host:
                return c.mark_host(out)
            c.count("copy to device")
            return out
        if name in ("tolist", "numpy"):
            if not host:
                c.count(name)
            out = func(*args, **kwargs)
            return out
        target = "host" if name == "cpu" else "device" if name == "cuda" else _target_device(args, kwargs)
        if target == "other":
            other = kwargs.get("other", next(a for a in args[1:] if isinstance(a, torch.Tensor)))
            target = "host" if c.is_host(other) else "device"
        out = func(*args, **kwargs)
        if target is None or (target == "host") == host:
            return out
        if out is self_tensor:  # on CPU a move is no copy; a clone keeps the two tensors apart
            out = out.clone()
        if not _pinned_async(kwargs, self_tensor, out):
            c.count("copy to host" if target == "host" else "copy to device")
        return c.mark_host(out) if target == "host" else c.mark_device(out)


def device_constant(values, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """torch.tensor(values, dtype=dtype, device=device) for a few numbers, each written by a fill on the device
    instead of copied from the host (a copy waits for the device queue)."""
    return torch.stack([torch.full((), v, dtype=dtype, device=device) for v in values])


@contextlib.contextmanager
def gpu_paths():
    """The CPU engine on the ops a CUDA run takes: the torch rulebook builders and pair loops instead of the
    numba ones, torch BatchNorm, the torch ROI pooling and ball query, NMS's IoUs of all pairs at once, and one
    intra-op thread (the engine's two-way CPU splits would run half the ops in a helper thread, out of the
    counter's sight)."""
    from . import boxes, point_pool, roi_pool
    from .sparse import conv, cpu_kernels, norm, rulebook

    subm, strided = rulebook._build_subm, rulebook._build_strided
    threads = torch.get_num_threads()
    with contextlib.ExitStack() as stack:
        for target, name, value in (
                (rulebook, "_build_subm", lambda indices, shape, kernel, cpu_builder: subm(indices, shape, kernel,
                                                                                          False)),
                (rulebook, "_build_strided", lambda *a: strided(*a[:-1], False)),
                (conv, "_USE_DIRECT_KERNELS", False),
                (cpu_kernels, "_NUMBA_DTYPES", ()),
                (norm, "_DTYPES", ()),
                (roi_pool, "uses_numba_kernels", lambda tensor: False),
                (point_pool, "uses_numba_kernels", lambda tensor: False),
                (boxes, "_iou_on_demand", lambda device: False)):
            stack.enter_context(mock.patch.object(target, name, value))
        torch.set_num_threads(1)
        stack.callback(torch.set_num_threads, threads)
        yield
