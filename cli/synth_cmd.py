"""`btc-prep synth`: write a deterministic ray-cast synthetic dataset in the KITTI layout."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click

from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig
from cli.errors import Command

_DEFAULT = SynthConfig()


@click.command("synth", cls=Command)
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset root: writes training/{velodyne,label_2,calib} and ImageSets/{train,val}.txt.")
@click.option("--frames", default=_DEFAULT.frames, show_default=True, type=click.IntRange(min=0))
@click.option("--seed", default=_DEFAULT.seed, show_default=True, type=click.IntRange(min=0))
@click.option("--fov", "fov", default=str(int(_DEFAULT.fov_deg)), show_default=True, type=click.Choice(["90", "360"]),
              help="Horizontal LiDAR field of view in degrees (90: the front quarter, which covers the camera).")
@click.option("--azimuth-step", "azimuth_step", default=_DEFAULT.azimuth_step_deg, show_default=True,
              type=click.FloatRange(min=0, max=5, min_open=True), help="Degrees between azimuth columns.")
@click.option("--train-fraction", default=_DEFAULT.train_fraction, show_default=True,
              type=click.FloatRange(0, 1), help="Share of frames listed in ImageSets/train.txt (the rest: val).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1),
              help="Processes generating frames; the output does not depend on it.")
@click.option("--quiet", is_flag=True, help="No progress bar or summary.")
def synth(out: Path, frames: int, seed: int, fov: str, azimuth_step: float, train_fraction: float, workers: int,
          quiet: bool) -> None:
    """Generate FRAMES synthetic LiDAR frames (cars, pedestrians, cyclists, occluders) under OUT."""
    config = dataclasses.replace(_DEFAULT, frames=frames, seed=seed, fov_deg=float(fov),
                                 azimuth_step_deg=azimuth_step, train_fraction=train_fraction)
    summary = write_dataset(out, config, progress=not quiet, workers=workers)
    if not quiet:
        click.echo(summary.format())
