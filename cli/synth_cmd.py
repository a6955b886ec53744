"""`btc-prep synth`: write a deterministic ray-cast synthetic dataset in the KITTI layout or as a Waymo v2 root."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click
from click.core import ParameterSource

from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig
from btc_prep.waymo.synth import WaymoSynthConfig, write_waymo_root
from cli.errors import Command

_DEFAULT = SynthConfig()
_WAYMO = WaymoSynthConfig()
_KITTI_ONLY = ("frames", "fov", "azimuth_step", "train_fraction")
_WAYMO_ONLY = ("train_segments", "val_segments", "segment_frames")


@click.command("synth", cls=Command)
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset root. kitti: training/{velodyne,label_2,calib} and ImageSets/{train,val}.txt; "
                   "waymo: {training,validation}/COMPONENT/SEGMENT.parquet (Waymo v2).")
@click.option("--format", "fmt", default="kitti", show_default=True, type=click.Choice(["kitti", "waymo"]),
              help="Layout of the dataset written.")
@click.option("--frames", default=_DEFAULT.frames, show_default=True, type=click.IntRange(min=0),
              help="kitti: frames written.")
@click.option("--seed", default=_DEFAULT.seed, show_default=True, type=click.IntRange(min=0))
@click.option("--fov", "fov", default=str(int(_DEFAULT.fov_deg)), show_default=True, type=click.Choice(["90", "360"]),
              help="kitti: horizontal LiDAR field of view in degrees (90: the front quarter, which covers the camera).")
@click.option("--azimuth-step", "azimuth_step", default=_DEFAULT.azimuth_step_deg, show_default=True,
              type=click.FloatRange(min=0, max=5, min_open=True), help="kitti: degrees between azimuth columns.")
@click.option("--train-fraction", default=_DEFAULT.train_fraction, show_default=True,
              type=click.FloatRange(0, 1), help="kitti: share of frames listed in ImageSets/train.txt (the rest: val).")
@click.option("--train-segments", default=_WAYMO.training_segments, show_default=True, type=click.IntRange(min=0),
              help="waymo: segments in training/.")
@click.option("--val-segments", default=_WAYMO.validation_segments, show_default=True, type=click.IntRange(min=0),
              help="waymo: segments in validation/.")
@click.option("--segment-frames", default=_WAYMO.frames, show_default=True, type=click.IntRange(min=1),
              help="waymo: frames per segment (10 Hz).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1),
              help="Processes generating frames (kitti) or segments (waymo); the output does not depend on it.")
@click.option("--quiet", is_flag=True, help="No progress bar or summary.")
@click.pass_context
def synth(ctx: click.Context, out: Path, fmt: str, frames: int, seed: int, fov: str, azimuth_step: float,
          train_fraction: float, train_segments: int, val_segments: int, segment_frames: int, workers: int,
          quiet: bool) -> None:
    """Generate synthetic LiDAR frames (cars, pedestrians, cyclists, occluders) under OUT."""
    other = _WAYMO_ONLY if fmt == "kitti" else _KITTI_ONLY
    given = [name for name in other if ctx.get_parameter_source(name) is not ParameterSource.DEFAULT]
    if given:
        raise click.UsageError(f"--{given[0].replace('_', '-')} does not apply to --format {fmt}")
    if fmt == "waymo":
        summary = write_waymo_root(out, dataclasses.replace(_WAYMO, seed=seed, training_segments=train_segments,
                                                            validation_segments=val_segments, frames=segment_frames),
                                   workers=workers, progress=not quiet)
    else:
        config = dataclasses.replace(_DEFAULT, frames=frames, seed=seed, fov_deg=float(fov),
                                     azimuth_step_deg=azimuth_step, train_fraction=train_fraction)
        summary = write_dataset(out, config, progress=not quiet, workers=workers)
    if not quiet:
        click.echo(summary.format())
