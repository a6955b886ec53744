"""`python -m cli.demo` (what `./run.sh demo` runs): the end-to-end job on generated data."""

from __future__ import annotations

from pathlib import Path

import click

from btc_model.config import load_config
from btc_model.demo import (DEFAULT_CONFIG, DEMO_EPOCHS, DEMO_FRAMES, WAYMO_CONFIG, WAYMO_EPOCHS,
                            WAYMO_SEGMENT_FRAMES, WAYMO_SEGMENTS, KittiDemo, WaymoDemo, run_demo)
from cli.errors import Command


def _segments(ctx, param, value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        train, val = (int(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected TRAIN,VAL segment counts such as 20,4") from None
    if train < 1 or val < 1:
        raise click.BadParameter(f"{value!r}: both counts must be >= 1")
    return train, val


@click.command(cls=Command)
@click.option("--dataset", type=click.Choice(["kitti", "waymo"]), default="kitti", show_default=True,
              help="kitti: frames in the KITTI layout, the KITTI AP table. waymo: a Waymo v2 root (360 deg), the "
                   "Waymo AP / APH table.")
@click.option("--out", "out_dir", default="demo_out", show_default=True, type=click.Path(file_okay=False, path_type=Path),
              help="Everything the job writes goes here (data, tables, checkpoints, predictions).")
@click.option("--frames", type=click.IntRange(min=1),
              help=f"kitti: synthetic frames to generate, half train, half val (>= 4; default {DEMO_FRAMES}). "
                   f"waymo: frames per segment (default {WAYMO_SEGMENT_FRAMES}).")
@click.option("--segments", callback=_segments,
              help=f"waymo only: TRAIN,VAL segment counts (default {','.join(map(str, WAYMO_SEGMENTS))}).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0),
              help="Fixes the generated scenes and the training runs (initialisation, data order, augmentation).")
@click.option("--epochs", type=click.IntRange(min=1),
              help=f"Training epochs (default kitti {DEMO_EPOCHS}, waymo {WAYMO_EPOCHS}; the tiny configs' own 2 "
                   "are for smoke runs).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help=f"Default: {DEFAULT_CONFIG} (kitti), {WAYMO_CONFIG} (waymo).")
def main(dataset: str, out_dir: Path, frames: int | None, segments: tuple[int, int] | None, seed: int,
         epochs: int | None, config_path: Path | None) -> None:
    """synth -> build-gtdb -> assemble-shapes -> bake-labels -> btc-train -> evaluation, then the AP table; the
    KITTI job also trains BtcDet_1 (no shape occupancy) beside BtcDet and prints the two side by side."""
    if dataset == "kitti":
        if segments is not None:
            raise click.UsageError("--segments is for --dataset waymo")
        if frames is not None and frames < 4:
            raise click.BadParameter(f"{frames} is smaller than the minimum 4 (half train, half val)",
                                     param_hint="'--frames'")
        demo = KittiDemo(frames or DEMO_FRAMES)
        epochs = epochs or DEMO_EPOCHS
    else:
        demo = WaymoDemo(segments or WAYMO_SEGMENTS, frames or WAYMO_SEGMENT_FRAMES)
        epochs = epochs or WAYMO_EPOCHS
    config = load_config(config_path or demo.config_name)
    result = run_demo(out_dir, seed=seed, epochs=epochs, config=config, log=click.echo, dataset=demo)
    click.echo(result.format(), nl=False)


if __name__ == "__main__":
    main()
