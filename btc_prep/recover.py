"""Shape-miss recovery experiment (paper Sec. 1.2, Fig. 2): add S-bar points to a scan only inside one kind of
shape-miss region, and write the result as a KITTI-layout copy of a split (rerun NR / EO / EO+SM / EO+SM+SO with
any detector).

Kinds of an S-bar point of object A, by the spherical voxel v it falls in (docs/occupancy.md):
  eo (external occlusion): v is in R_OC and the first return on v's ray is not one of A's points (the first-hit
      voxel holds no scan point inside A's box): something else hides v;
  so (self-occlusion): v is in R_OC and the first-hit voxel holds a scan point inside A's box: A's own
      surface hides v;
  sm (signal miss): v is in R_SM.
Points in occupied voxels (already observed), in visible free space (in front of the first return) or outside
the grid are never added.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .geometry import from_canonical, points_in_boxes
from .kitti import read_calib, write_velodyne
from .labels import SceneSource, SceneTask
from .runtime import OutputStage, map_frames
from .scans import VelodyneScans
from .spherical import OCCLUDED, OCCUPIED, SIGNAL_MISS, RegionConfig, SphericalGrid, regions_from_indices, \
    voxel_indices

KINDS = ("eo", "sm", "so")
KIND_CODE = {"eo": 1, "sm": 2, "so": 4}
PAPER_MODES = ("eo", "eo+sm", "eo+sm+so")


def parse_mode(mode: str) -> frozenset[str]:
    """'eo+sm' -> {'eo', 'sm'}; any '+'-joined combination of eo, sm, so."""
    kinds = frozenset(k.strip().lower() for k in mode.split("+") if k.strip())
    if not kinds or not kinds <= set(KINDS):
        raise ValueError(f"mode {mode!r}: expected '+'-joined kinds from {KINDS}, e.g. {', '.join(PAPER_MODES)}")
    return kinds


def shape_miss_kinds(points: np.ndarray, boxes: np.ndarray, shapes: list[np.ndarray], grid: SphericalGrid,
                     region: RegionConfig = RegionConfig()) -> list[np.ndarray]:
    """Per object, a uint8 code per S-bar point (canonical shapes placed at the boxes): 1 eo, 2 sm, 4 so, 0 none."""
    idx = voxel_indices(points, grid)
    regions = regions_from_indices(idx, grid, region)
    flags = regions.flags
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    inside = points_in_boxes(points, boxes) & (idx[:, :1] >= 0)
    out = []
    for j, (box, shape) in enumerate(zip(boxes, shapes)):
        codes = np.zeros(len(shape), dtype=np.uint8)
        if len(shape):
            own = np.zeros(grid.shape, dtype=bool)
            o = idx[inside[:, j]]
            own[o[:, 0], o[:, 1], o[:, 2]] = True
            s = voxel_indices(from_canonical(np.asarray(shape)[:, :3], box), grid)
            ok = np.flatnonzero(s[:, 0] >= 0)
            ir, ip, it = s[ok, 0], s[ok, 1], s[ok, 2]
            f = flags[ir, ip, it]
            free = (f & OCCUPIED) == 0
            occ = free & ((f & OCCLUDED) != 0)
            self_hidden = own[np.minimum(regions.first_hit[ip, it], grid.shape[0] - 1), ip, it]
            codes[ok[occ & self_hidden]] = KIND_CODE["so"]
            codes[ok[occ & ~self_hidden]] = KIND_CODE["eo"]
            codes[ok[free & ((f & SIGNAL_MISS) != 0)]] = KIND_CODE["sm"]
        out.append(codes)
    return out


def recover_scene(points: np.ndarray, boxes: np.ndarray, shapes: list[np.ndarray], kinds: frozenset[str],
                  grid: SphericalGrid, region: RegionConfig = RegionConfig()) -> tuple[np.ndarray, dict[str, int]]:
    """The scan with the S-bar points of the chosen kinds appended (float32 (N + added, 4)), and counts per kind.

    Added points get the mean intensity of the object's own returns (0 for an object without returns)."""
    points = np.asarray(points, dtype=np.float32)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    codes = shape_miss_kinds(points, boxes, shapes, grid, region)
    inside = points_in_boxes(points, boxes)
    wanted = sum(KIND_CODE[k] for k in kinds)
    counts = {k: 0 for k in KINDS}
    added = []
    for j, (box, shape, code) in enumerate(zip(boxes, shapes, codes)):
        for k in KINDS:
            counts[k] += int(np.count_nonzero(code == KIND_CODE[k])) if k in kinds else 0
        sel = (code & wanted) != 0
        if not sel.any():
            continue
        own = points[inside[:, j], 3]
        intensity = float(own.mean()) if len(own) else 0.0
        world = from_canonical(np.asarray(shape)[sel, :3], box)
        added.append(np.column_stack([world, np.full(len(world), intensity)]).astype(np.float32))
    return np.concatenate([points, *added]) if added else points, counts


@dataclass
class RecoverSummary:
    split: str
    mode: str
    frames: int
    objects: int
    added: dict[str, int]
    out_root: Path

    def format(self) -> str:
        parts = ", ".join(f"{k} {v}" for k, v in self.added.items() if k in parse_mode(self.mode))
        return (f"recover-shapes {self.split} ({self.mode}): {self.frames} frames, {self.objects} objects -> "
                f"{self.out_root}\n  points added: {parts}")


def _recover_frame(args: tuple[SceneTask, frozenset[str], SphericalGrid, Path]) -> tuple[dict[str, int], int]:
    task, kinds, grid, staged_path = args
    new_points, counts = recover_scene(task.read_scan(), task.boxes, task.shapes, kinds, grid)
    write_velodyne(staged_path, new_points)
    return counts, len(task.boxes)


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        dst.hardlink_to(src)
    except OSError:
        shutil.copyfile(src, dst)


def recover_split(data_root: str | Path, gtdb_dir: str | Path, split: str, out_root: str | Path, mode: str,
                  shapes_dir: str | Path | None = None, classes: tuple[str, ...] = ("Car",),
                  grid: SphericalGrid = SphericalGrid(), workers: int = 1, progress: bool = False) -> RecoverSummary:
    """Write OUT/ImageSets/{split}.txt and, per frame, the recovered velodyne scan plus copies (hard links where
    possible) of label_2, calib and image_2 at the same relative paths as in the data root.

    Everything is staged and moved into place only when every frame succeeded; OUT may not be, hold or lie in
    the data root's folders."""
    kinds = parse_mode(mode)
    data_root, out_root = Path(data_root), Path(out_root)
    source = SceneSource(data_root, gtdb_dir, split, shapes_dir, classes)
    if not isinstance(source.scan_source, VelodyneScans):
        raise InputError(source.gtdb.frames_path, f"recover-shapes writes a KITTI layout; this is a "
                                                  f"{source.gtdb.dataset} gtdb")
    totals = {k: 0 for k in KINDS}
    objects = 0
    rel = {fid: Path(source.scans[fid].path) for fid in source.frame_ids}
    copies: list[Path] = []  # label_2, calib and image_2 files, relative to the data root
    for fid in source.frame_ids:
        for name in ("label", "calib"):
            if name in source.frame_files:
                copies.append(Path(source.frame_files[name][fid]))
        if "calib" in source.frame_files:
            # The copy is what readers of the recovered dataset get: a bad calib is refused before any write.
            read_calib(data_root / source.frame_files["calib"][fid])
        if "label" in source.frame_files:
            image = Path(source.frame_files["label"][fid]).parent.parent / "image_2" / f"{fid}.png"
            if (data_root / image).is_file():
                copies.append(image)
    image_set = Path("ImageSets") / f"{split}.txt"
    written = [image_set] + list(rel.values()) + copies
    inputs = source.input_paths() + sorted({(data_root / c).parent for c in copies}) + [data_root / image_set]
    outputs = sorted({(out_root / f).parent for f in written})
    with OutputStage(out_root, inputs=inputs, outputs=outputs) as stage:
        tasks = [(source.task(i), kinds, grid, stage.file(out_root / rel[source.frame_ids[i]]))
                 for i in range(len(source))]
        for counts, n in map_frames(_recover_frame, tasks, workers, desc=f"recover-shapes {split}",
                                    progress=progress, chunksize=2):
            objects += n
            for k in KINDS:
                totals[k] += counts[k]
        stage.file(out_root / image_set).write_text("".join(f"{fid}\n" for fid in source.frame_ids))
        for r in copies:
            _copy(data_root / r, stage.file(out_root / r))
    return RecoverSummary(split=split, mode="+".join(k for k in KINDS if k in kinds), frames=len(source),
                          objects=objects, added=totals, out_root=out_root)
