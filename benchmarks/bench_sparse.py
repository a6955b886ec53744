"""Sparse conv engine on KITTI-sized frames vs spconv's CPU build at one thread (its only correct CPU mode).

Frames: real scans from ../shared/kitti_sample (FOV-cropped), and a ray-cast synthetic frame when
btc_prep.synth is present, voxelized at 0.05 x 0.05 x 0.1 m in x [0, 70.4], y [-40, 40], z [-3, 1]
-> grid (41, 1600, 1408). Ours runs at torch.set_num_threads(2) (and 1, for the scaling), spconv at 1. Times
are medians over rounds in which every engine and setting runs once, in turn.

    .venv/bin/python benchmarks/bench_sparse.py [--repeats 9] [--frames 000000,000001]
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from btc_model import sparse as ours
from btc_model.sparse import SparseTensor, build_conv, build_subm, weight_to_spconv2
from btc_prep.kitti import fov_mask, png_size, read_calib, read_velodyne

GRID_LO = np.array([0.0, -40.0, -3.0])
VOXEL = np.array([0.05, 0.05, 0.1])
SHAPE = (41, 1600, 1408)
OUR_THREADS, SPCONV_THREADS = 2, 1


def kitti_root() -> Path:
    env = os.environ.get("BTCDET_KITTI_SAMPLE")
    return Path(env) if env else REPO.parent / "shared" / "kitti_sample"


def voxelize(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique (z, y, x) voxels and the mean (x, y, z, reflectance) of their points."""
    ijk = np.floor((points[:, :3] - GRID_LO) / VOXEL).astype(np.int64)
    ok = (ijk >= 0).all(1) & (ijk[:, 0] < SHAPE[2]) & (ijk[:, 1] < SHAPE[1]) & (ijk[:, 2] < SHAPE[0])
    zyx = ijk[ok][:, ::-1]
    coords, inverse = np.unique(zyx, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    feats = np.zeros((len(coords), 4))
    np.add.at(feats, inverse, points[ok])
    feats /= np.bincount(inverse)[:, None]
    return coords.astype(np.int32), feats.astype(np.float32)


def kitti_frame(frame_id: str, root: Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The voxelized FOV points of ROOT/training/*/<frame_id> (default: the KITTI sample)."""
    root = (kitti_root() if root is None else root) / "training"
    points = read_velodyne(root / "velodyne" / f"{frame_id}.bin")
    calib = read_calib(root / "calib" / f"{frame_id}.txt")
    image = root / "image_2" / f"{frame_id}.png"
    size = png_size(image) if image.is_file() else (1242, 375)
    return voxelize(points[fov_mask(points, calib, size)])


def synth_frame(index: int) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        from btc_prep.synth import SynthConfig, generate_frame
    except ImportError:
        return None
    frame = generate_frame(SynthConfig(), index)
    return voxelize(frame.points[fov_mask(frame.points, frame.calib, frame.image_size)])


def batch_of(frames: list[tuple[np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor]:
    coords = np.concatenate([np.c_[np.full(len(c), b, np.int32), c] for b, (c, _) in enumerate(frames)])
    feats = np.concatenate([f for _, f in frames])
    return torch.from_numpy(coords).contiguous(), torch.from_numpy(feats)


# ----------------------------------------------------------------------------------------------
# networks, built from one definition for both libraries (same constructor signatures)
def backbone(lib, c_in: int = 4) -> nn.Module:
    """SECOND / OpenPCDet VoxelBackBone8x without conv_out: channels 16, 32, 64, 64; BN eps 1e-3."""
    def block(cin, cout, kind, key, stride=1, padding=1):
        conv = (lib.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=key) if kind == "subm" else
                lib.SparseConv3d(cin, cout, 3, stride=stride, padding=padding, bias=False, indice_key=key))
        return [conv, nn.BatchNorm1d(cout, eps=1e-3, momentum=0.01), nn.ReLU()]

    layers = block(c_in, 16, "subm", "subm1") + block(16, 16, "subm", "subm1")
    for cin, cout, i, pad in ((16, 32, 2, 1), (32, 64, 3, 1), (64, 64, 4, (0, 1, 1))):
        layers += block(cin, cout, "spconv", f"spconv{i}", 2, pad)
        layers += block(cout, cout, "subm", f"subm{i}") + block(cout, cout, "subm", f"subm{i}")
    return lib.SparseSequential(*layers)


def single(lib, kind: str) -> nn.Module:
    if kind == "subm":
        return lib.SubMConv3d(16, 16, 3, padding=1, bias=False, indice_key="a")
    return lib.SparseConv3d(16, 32, 3, stride=2, padding=1, bias=False, indice_key="b")


def copy_to_spconv(src: nn.Module, dst: nn.Module) -> None:
    state = {k: (weight_to_spconv2(v) if v.dim() == 5 else v) for k, v in src.state_dict().items()}
    dst.load_state_dict(state)


# ----------------------------------------------------------------------------------------------
# engines
def load_spconv():
    """spconv.pytorch with its CUDA stream lookup patched out (backward asks for it even on CPU), or None."""
    try:
        import spconv.pytorch as sp
        import spconv.pytorch.ops as sp_ops
    except Exception as exc:  # noqa: BLE001 - any failure means "not available"; reason printed
        print(f"spconv not usable: {exc!r}")
        return None
    sp_ops.get_current_stream = lambda: 0
    return sp


def make_input(lib_name, sp, coords, feats, batch, requires_grad):
    f = feats.clone().requires_grad_(requires_grad)
    if lib_name == "ours":
        return SparseTensor(f, coords, SHAPE, batch), f
    return sp.SparseConvTensor(f, coords, list(SHAPE), batch), f


def site_probe(indices: torch.Tensor, channels: int) -> torch.Tensor:
    """Fixed pseudo-random weights per (site, channel), a function of the site only, so the loss
    sum(out * probe) is the same for both engines whatever order their output rows come in. (A plain
    sum would give near-zero gradients after BatchNorm, and compare rounding noise only.)"""
    i = indices.long()
    key = (((i[:, 0] * SHAPE[0] + i[:, 1]) * SHAPE[1] + i[:, 2]) * SHAPE[2] + i[:, 3]).double()
    return torch.sin(key[:, None] * 0.7071 + torch.arange(channels, dtype=torch.float64, device=i.device)).float()


def run_once(net, lib_name, sp, coords, feats, batch, backward):
    """One forward (and backward) pass, from freed gradients as in a training step: accumulating into old ones
    would add an element-wise add per parameter that a training loop does not pay."""
    net.zero_grad(set_to_none=True)
    x, f = make_input(lib_name, sp, coords, feats, batch, backward)
    out = net(x)
    if backward:
        (out.features * site_probe(out.indices, out.features.shape[1])).sum().backward()
    return out, f


def median_ms(fn, repeats: int) -> float:
    fn()
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def interleaved_ms(fns: dict[str, tuple[int, object]], repeats: int) -> dict[str, float]:
    """Median ms of each (threads, fn), the fns taking turns within every round, so that a change in what else
    the shared machine is doing hits all of them alike instead of whichever ran during it."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for round_no in range(repeats + 2):
        for name, (threads, fn) in fns.items():
            torch.set_num_threads(threads)
            t0 = time.perf_counter()
            fn()
            if round_no >= 2:  # two warm-up rounds: JIT, allocator, caches
                times[name].append(time.perf_counter() - t0)
    torch.set_num_threads(OUR_THREADS)
    return {name: 1e3 * statistics.median(v) for name, v in times.items()}


def thread_scaling(repeats: int = 15) -> float:
    """How much faster two threads finish a fixed pure-compute job than one (2.0 on two free cores): the bound
    on any two-thread speed-up on this machine. A numba loop without the GIL, run split over two threads."""
    import numba
    from concurrent.futures import ThreadPoolExecutor

    @numba.njit(nogil=True)
    def spin(values, rounds):
        acc = 0.0
        for _ in range(rounds):
            for v in values:
                acc = acc * 0.999999 + v
        return acc

    values = np.random.default_rng(0).random(4096)
    with ThreadPoolExecutor(1) as pool:
        one = median_ms(lambda: spin(values, 400), repeats)
        two = median_ms(lambda: (pool.submit(spin, values, 200), spin(values, 200))[0].result(), repeats)
    return one / two


def sorted_rows(indices: torch.Tensor) -> torch.Tensor:
    i = indices.long()
    return torch.argsort(((i[:, 0] * SHAPE[0] + i[:, 1]) * SHAPE[1] + i[:, 2]) * SHAPE[2] + i[:, 3])


def _grads(net: nn.Module, feats: torch.Tensor) -> list[torch.Tensor]:
    """Input-feature gradient and every parameter gradient, sparse-conv weights in spconv 2.x layout."""
    out = [feats.grad.double()]
    for p in net.parameters():
        out.append((weight_to_spconv2(p.grad) if p.dim() == 5 else p.grad).double())
    return out


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30))


@dataclass
class Agreement:
    out_diff: float  # max |ours - spconv| / max |spconv| over output features (same sites required)
    grad_err_ours: float  # worst gradient error vs a float64 run of our engine, relative per tensor
    grad_err_spconv: float


def compare(net_a, net_b, sp, coords, feats, batch) -> Agreement:
    """Outputs of ours vs spconv (both float32); gradients of each vs a float64 reference, because float32
    gradients through many BatchNorm layers differ by more than 1e-5 between any two summation orders."""
    torch.set_num_threads(SPCONV_THREADS)
    ref64 = copy.deepcopy(net_a).double()
    for net in (net_a, net_b, ref64):
        net.zero_grad()
    out_a, f_a = run_once(net_a, "ours", sp, coords, feats, batch, True)
    out_b, f_b = run_once(net_b, "spconv", sp, coords, feats, batch, True)
    out_r, f_r = run_once(ref64, "ours", sp, coords, feats.double(), batch, True)
    torch.set_num_threads(OUR_THREADS)
    ia, ib = out_a.indices[sorted_rows(out_a.indices)], out_b.indices[sorted_rows(out_b.indices)]
    if not torch.equal(ia.int(), ib.int()):
        return Agreement(float("inf"), float("nan"), float("nan"))
    out_diff = _rel(out_a.features[sorted_rows(out_a.indices)].detach(),
                    out_b.features[sorted_rows(out_b.indices)].detach())
    ref = _grads(ref64, f_r)
    err_a = max(_rel(a, r) for a, r in zip(_grads(net_a, f_a), ref))
    grads_b = [f_b.grad] + [p.grad for p in net_b.parameters()]
    err_b = max(_rel(b, r) for b, r in zip(grads_b, ref))
    return Agreement(out_diff, err_a, err_b)


@dataclass
class Row:
    case: str
    batch: int
    sites: int
    ours_fwd: float
    ours_fb: float
    ours_fb_1thread: float
    sp_fwd: float | None
    sp_fb: float | None
    diff: Agreement | None
    mem_ours: float | None = None
    mem_sp: float | None = None


def peak_rss_mb(case: str, engine: str, frames: str, batch: int) -> float | None:
    """Peak RSS growth (MB) over one fwd+bwd (rulebooks included), in a fresh process after a warm-up pass."""
    cmd = [sys.executable, __file__, "--_memory", f"{case},{engine},{batch}", "--frames", frames,
           "--threads", str(OUR_THREADS)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    for line in res.stdout.splitlines():
        if line.startswith("PEAK_MB "):
            return float(line.split()[1])
    return None


def memory_probe(spec: str, frames: list[str]) -> None:
    case, engine, batch = spec.split(",")
    batch = int(batch)
    coords, feats = load_batch(frames, batch)
    sp = load_spconv() if engine == "spconv" else None
    torch.set_num_threads(OUR_THREADS if engine == "ours" else SPCONV_THREADS)
    lib = ours if engine == "ours" else sp
    net = backbone(lib) if case == "backbone" else single(lib, case)
    if case != "backbone":
        feats = torch.randn(len(coords), 16, generator=torch.Generator().manual_seed(0))
    # A pass over a few sites first, so that JIT compilation (numba, for ours) and library start-up are not
    # counted as the engine's memory; the measured pass still builds all its rulebooks.
    run_once(net, engine, sp, coords[:256], feats[:256], 1, True)
    base = _reset_peak_rss_kb()
    run_once(net, engine, sp, coords, feats, batch, True)
    print(f"PEAK_MB {(_status_kb('VmHWM') - base) / 1024:.1f}")


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def _reset_peak_rss_kb() -> int:
    """Reset the kernel's peak-RSS mark (Linux clear_refs 5) and return the current RSS in kB."""
    Path("/proc/self/clear_refs").write_text("5")
    return _status_kb("VmRSS")


_FRAME_CACHE: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def load_batch(frames: list[str], batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    chosen = []
    for fid in frames[:batch]:
        if fid not in _FRAME_CACHE:
            _FRAME_CACHE[fid] = synth_frame(int(fid[6:])) if fid.startswith("synth:") else kitti_frame(fid)
        chosen.append(_FRAME_CACHE[fid])
    return batch_of(chosen)


def bench_rows(label: str, frames: list[str], sp, repeats: int, with_memory: bool) -> list[Row]:
    rows = []
    for batch in (1, 2):
        coords, feats4 = load_batch(frames, batch)
        feats16 = torch.randn(len(coords), 16, generator=torch.Generator().manual_seed(0))
        for case in ("subm", "spconv", "backbone"):
            torch.manual_seed(1)
            net = backbone(ours) if case == "backbone" else single(ours, case)
            feats = feats4 if case == "backbone" else feats16
            reps = repeats if case != "backbone" else max(3, repeats // 2)
            fns = {
                "fwd": (OUR_THREADS, lambda: run_once(net, "ours", sp, coords, feats, batch, False)),
                "fb": (OUR_THREADS, lambda: run_once(net, "ours", sp, coords, feats, batch, True)),
                "fb1": (1, lambda: run_once(net, "ours", sp, coords, feats, batch, True)),
            }
            if sp is not None:
                ref = backbone(sp) if case == "backbone" else single(sp, case)
                copy_to_spconv(net, ref)
                fns["sp_fwd"] = (SPCONV_THREADS, lambda: run_once(ref, "spconv", sp, coords, feats, batch, False))
                fns["sp_fb"] = (SPCONV_THREADS, lambda: run_once(ref, "spconv", sp, coords, feats, batch, True))
            ms = interleaved_ms(fns, reps)
            row = Row(f"{label} {case}", batch, len(coords), ms["fwd"], ms["fb"], ms["fb1"], ms.get("sp_fwd"),
                      ms.get("sp_fb"), None)
            if sp is not None:
                row.diff = compare(net, ref, sp, coords, feats, batch)
            if with_memory and case == "backbone" and not label.startswith("synth"):
                row.mem_ours = peak_rss_mb(case, "ours", ",".join(frames), batch)
                if sp is not None:
                    row.mem_sp = peak_rss_mb(case, "spconv", ",".join(frames), batch)
            rows.append(row)
            print(f"  done {row.case} batch {batch}", file=sys.stderr)
    return rows


def rulebook_times(frames: list[str], repeats: int) -> list[tuple[str, int, float, float, float, float]]:
    """(frame, batch, SubM numba, SubM torch, strided numba, strided torch) ms: the CPU builders vs the torch
    ones (what a GPU runs), both on one thread here."""
    out = []
    for batch in (1, 2):
        coords, _ = load_batch(frames, batch)
        ms = interleaved_ms({
            f"{kind} {builder}": (1, (lambda kind=kind, cpu=builder == "numba":
                                      build_subm(coords, SHAPE, (3, 3, 3), cpu_builder=cpu) if kind == "subm" else
                                      build_conv(coords, SHAPE, (3, 3, 3), (2, 2, 2), (1, 1, 1), cpu_builder=cpu)))
            for kind in ("subm", "conv") for builder in ("numba", "torch")}, repeats)
        out.append((frames[0], batch, ms["subm numba"], ms["subm torch"], ms["conv numba"], ms["conv torch"]))
    return out


def fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--frames", default="000000,000001", help="two KITTI frame ids (batch 1 uses the first)")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--threads", type=int, default=2, help="torch threads for our engine (spconv always 1)")
    ap.add_argument("--no-synth", action="store_true")
    ap.add_argument("--_memory", help=argparse.SUPPRESS)
    args = ap.parse_args()
    frames = args.frames.split(",")
    global OUR_THREADS
    OUR_THREADS = args.threads
    if args._memory:
        memory_probe(args._memory, frames)
        return
    if not (kitti_root() / "training" / "velodyne").is_dir():
        sys.exit(f"KITTI sample not found at {kitti_root()} (set BTCDET_KITTI_SAMPLE)")
    sp = load_spconv()
    print(f"torch {torch.__version__}; ours at {OUR_THREADS} threads, spconv at {SPCONV_THREADS} thread; "
          f"median of {args.repeats} (backbone {max(3, args.repeats // 2)}); times in ms")
    if sp is not None:
        import spconv

        print(f"spconv {spconv.__version__} (CPU build, backward via patched stream lookup)")
    rows = bench_rows(f"kitti {frames[0]}", frames, sp, args.repeats, not args.no_memory)
    synth_note = ""
    try:
        if args.no_synth:
            synth_note = "synthetic frame skipped (--no-synth)"
        elif synth_frame(0) is not None:
            rows += bench_rows("synth 0", ["synth:0", "synth:1"], sp, args.repeats, False)
        else:
            synth_note = "btc_prep.synth not present: no synthetic frame"
    except Exception as exc:  # noqa: BLE001 - the synthetic generator belongs to another module; report, go on
        synth_note = f"synthetic frame skipped: {exc!r}"

    head = (f"| {'case':<22} | B | {'sites':>6} | ours fwd | ours f+b | ours f+b 1 thr | spconv fwd | spconv f+b |"
            f" f+b ratio | out diff | grad err vs fp64 ours / spconv | peak MB ours / spconv |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for r in rows:
        ratio = None if r.sp_fb is None else r.ours_fb / r.sp_fb
        mem = "-" if r.mem_ours is None else f"{fmt(r.mem_ours, '.0f')} / {fmt(r.mem_sp, '.0f')}"
        agree = ("-", "-") if r.diff is None else (
            f"{r.diff.out_diff:.1e}", f"{r.diff.grad_err_ours:.1e} / {r.diff.grad_err_spconv:.1e}")
        print(f"| {r.case:<22} | {r.batch} | {r.sites:>6} | {r.ours_fwd:>8.1f} | {r.ours_fb:>8.1f} | "
              f"{r.ours_fb_1thread:>14.1f} | {fmt(r.sp_fwd):>10} | {fmt(r.sp_fb):>10} | {fmt(ratio, '.2f'):>9} | "
              f"{agree[0]:>8} | {agree[1]:>32} | {mem:>21} |")
    print()
    print("| rulebook, 1 thread, ms | B | SubM k3 numba | SubM k3 torch | SparseConv k3 s2 numba | SparseConv torch |")
    print("|---|---|---|---|---|---|")
    for fid, batch, subm, subm_t, conv, conv_t in rulebook_times(frames, args.repeats):
        print(f"| kitti {fid} | {batch} | {subm:.2f} | {subm_t:.2f} | {conv:.2f} | {conv_t:.2f} |")
    print(f"\nthis machine: two threads finish a pure-compute job {thread_scaling():.2f}x faster than one "
          "(2.00 on two free cores): the bound on any two-thread speed-up above")
    if synth_note:
        print(synth_note)
    if sp is None:
        print("spconv not installed: no reference columns (pip install spconv into the venv to get them)")


if __name__ == "__main__":
    main()
