"""`btc-prep synth` throughput against a naive numpy ray caster, measured in the same run.

    python benchmarks/bench_synth.py --frames 40 --baseline-frames 3

Rows: the numba caster alone (cast_scene, 1 and all numba threads), whole frames (scene sampling, casting,
labels) and the full dataset writer (files included) in one process and with --workers 2. The baseline
casts the same scenes with numpy: every ray against every primitive, one primitive at a time, first hit
only (no dropout, noise or per-object unoccluded counts, so it does less work than the caster). Its
first-hit owners are compared with the caster's on a noise-free, dropout-free config as a sanity check.
Target: >= 10 frames/s on 2 cores at 64 x 1125 rays per frame (90 deg FOV, 0.08 deg step).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time

import numba
import numpy as np

from btc_prep.synth import (
    OWNER_GROUND, OWNER_NONE, azimuth_grid, beam_elevations, cast_scene, generate_frame, scene_rng,
    write_dataset,
)
from btc_prep.synth_scene import (
    F_DROP, F_SX, F_SY, F_SZ, F_TYPE, F_X, F_Y, F_YAW, F_Z, PRIM_BOX, SynthConfig, sample_scene,
)


def naive_cast(objects, occluders, config: SynthConfig) -> np.ndarray:
    """First-hit owner per ray (beam-major) with numpy, no culling."""
    elev = beam_elevations(config)
    _, _, az = azimuth_grid(config)
    e, a = np.meshgrid(elev, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        best = np.where(d[:, 2] < 0, -config.sensor_height / d[:, 2], np.inf)
        owner = np.where(np.isfinite(best), OWNER_GROUND, OWNER_NONE)
        for k, entity in enumerate(list(objects) + list(occluders)):
            for p in entity.primitives:
                centre = p[[F_X, F_Y, F_Z]]
                if p[F_TYPE] == PRIM_BOX:
                    c, s = np.cos(p[F_YAW]), np.sin(p[F_YAW])
                    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
                    o = rot @ -centre
                    ld = d @ rot.T
                    half = p[[F_SX, F_SY, F_SZ]] / 2
                    t1 = (-half - o) / ld
                    t2 = (half - o) / ld
                    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
                    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
                    t = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
                else:
                    r, z0, z1 = p[F_SX] / 2, centre[2] - p[F_SZ] / 2, centre[2] + p[F_SZ] / 2
                    aa = d[:, 0] ** 2 + d[:, 1] ** 2
                    bb = -(centre[0] * d[:, 0] + centre[1] * d[:, 1])
                    cc = centre[0] ** 2 + centre[1] ** 2 - r * r
                    t_side = (-bb - np.sqrt(bb * bb - aa * cc)) / aa
                    z = t_side * d[:, 2]
                    t = np.where((t_side > 0) & (z >= z0) & (z <= z1), t_side, np.inf)
                    for zc in (z0, z1):
                        tc = zc / d[:, 2]
                        px, py = tc * d[:, 0] - centre[0], tc * d[:, 1] - centre[1]
                        t = np.where((tc > 0) & (px * px + py * py <= r * r) & (tc < t), tc, t)
                closer = t < best
                best = np.where(closer, t, best)
                owner = np.where(closer, k, owner)
    owner[best >= config.max_range] = OWNER_NONE
    return owner


def rate(fn, n: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    seconds = time.perf_counter() - t0
    return seconds, n / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--baseline-frames", type=int, default=3)
    parser.add_argument("--azimuth-step", type=float, default=SynthConfig().azimuth_step_deg)
    args = parser.parse_args()
    config = dataclasses.replace(SynthConfig(), azimuth_step_deg=args.azimuth_step)
    scenes = [sample_scene(config, scene_rng(config, i)) for i in range(max(args.frames, args.baseline_frames))]
    generate_frame(config, 0)  # JIT / cache load outside the timings
    threads = numba.get_num_threads()
    rows = []

    def cast(i: int) -> None:
        cast_scene(*scenes[i], config, config.seed, i)

    numba.set_num_threads(1)
    rows.append(("numba cast_scene, 1 thread", *rate(cast, args.frames)))
    numba.set_num_threads(threads)
    rows.append((f"numba cast_scene, {threads} threads", *rate(cast, args.frames)))
    rows.append(("generate_frame (scene + cast + labels)", *rate(lambda i: generate_frame(config, i), args.frames)))
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            summary = write_dataset(tmp, dataclasses.replace(config, frames=args.frames), progress=False,
                                    workers=workers)
        rows.append((f"write_dataset, {workers} worker(s), files included", summary.seconds, summary.frames_per_second))
    base = ("naive numpy cast (baseline)", *rate(lambda i: naive_cast(*scenes[i], config), args.baseline_frames))
    rows.append(base)

    exact = dataclasses.replace(config, range_noise_std=0.0, random_dropout=0.0, glass_dropout=0.0,
                                grazing_dropout_max=0.0)
    agree = total = 0
    for i in range(args.baseline_frames):
        objects, occluders = sample_scene(exact, scene_rng(exact, i))
        for o in occluders:
            o.primitives[:, F_DROP] = 0.0  # bush porosity off: compare geometry only
        ref = naive_cast(objects, occluders, exact)
        got = cast_scene(objects, occluders, exact, 0, i).owner
        ref = ref[ref != OWNER_NONE]
        total += len(ref)
        if len(got) == len(ref):
            agree += int((got == ref).sum())

    n_rays = len(beam_elevations(config)) * len(azimuth_grid(config)[2])
    points = summary.points / max(summary.frames, 1)
    print(f"synth: {n_rays} rays per frame ({config.fov_deg:.0f} deg FOV, {config.azimuth_step_deg} deg step), "
          f"{points:.0f} points per frame, {os.cpu_count()} CPUs, numba threads {threads}")
    print(f"{'method':<48} {'seconds':>8} {'frames/s':>9} {'x baseline':>11}")
    for name, seconds, fps in rows:
        print(f"{name:<48} {seconds:8.2f} {fps:9.1f} {fps / base[2]:11.1f}")
    print(f"first-hit owners equal to the numpy baseline: {agree}/{total} returns")


if __name__ == "__main__":
    main()
