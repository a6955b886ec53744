"""`btc-detect`: a trained checkpoint over unlabelled scans, written as KITTI result files (one per frame, a
leaderboard submission) and optionally one Parquet table. Argument parsing only; the work is btc_model.detect.

Exit status: 0 success, 1 bad input (one line on stderr naming the file), 2 bad usage (click).
"""

from __future__ import annotations

from pathlib import Path

import click
import torch

from btc_model.detect import ScanFrame, kitti_frames, run_detect, scan_folder_frames
from btc_model.infer import default_workers
from cli.errors import Command


def input_options(fn):
    """The frame source shared with btc-viz: a KITTI layout (--data-root, --split, --subset) or a folder of
    scans with one calib (--scans, --calib)."""
    options = [
        click.option("--data-root", type=click.Path(file_okay=False, path_type=Path), default=None,
                     help="KITTI layout: ROOT/ImageSets/SPLIT.txt and ROOT/SUBSET/{velodyne,calib,image_2}."),
        click.option("--split", default="test", show_default=True, help="With --data-root: the ImageSets file."),
        click.option("--subset", type=click.Choice(["testing", "training"]), default="testing", show_default=True,
                     help="With --data-root: the folder the frames are in (training for the labelled one)."),
        click.option("--scans", "scans_dir", type=click.Path(path_type=Path), default=None,
                     help="Instead of --data-root: a folder of .bin scans (frame id = file name)."),
        click.option("--calib", "calib_file", type=click.Path(path_type=Path), default=None,
                     help="With --scans: the one KITTI calib file of every scan."),
        click.option("--device", default="cuda" if torch.cuda.is_available() else "cpu", show_default=True),
        click.option("--batch-size", default=1, show_default=True, type=click.IntRange(min=1)),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


def frames_from_options(data_root: Path | None, split: str, subset: str, scans_dir: Path | None,
                        calib_file: Path | None) -> list[ScanFrame]:
    if (data_root is None) == (scans_dir is None):
        raise click.UsageError("give either --data-root (KITTI layout) or --scans with --calib")
    if scans_dir is not None:
        if calib_file is None:
            raise click.UsageError("--scans needs --calib")
        return scan_folder_frames(scans_dir, calib_file)
    if calib_file is not None:
        raise click.UsageError("--calib goes with --scans; a KITTI layout has a calib file per frame")
    return kitti_frames(data_root, split, subset)


@click.command(cls=Command)
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A btc-train checkpoint (its saved config sets the preprocessing).")
@input_options
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory for OUT/<frame>.txt, KITTI result lines with the score (16 fields).")
@click.option("--parquet", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also (or instead) write every detection as one Parquet table.")
@click.option("--workers", type=click.IntRange(min=0), default=default_workers,
              show_default="the usable CPUs less one, at most 8",
              help="Processes that build the samples while the model runs (0: in the main process). The results "
                   "do not depend on it.")
@click.version_option(package_name="btcdet")
def main(checkpoint, data_root, split, subset, scans_dir, calib_file, device, batch_size, out_dir, parquet,
         workers) -> None:
    """Detect objects in scans without labels: KITTI result files ready for a benchmark submission."""
    if out_dir is None and parquet is None:
        raise click.UsageError("give --out and/or --parquet")
    frames = frames_from_options(data_root, split, subset, scans_dir, calib_file)
    summary = run_detect(checkpoint, frames, out_dir=out_dir, parquet=parquet, device=device,
                         batch_size=batch_size, progress=True, workers=workers)
    click.echo(summary.format(), nl=False)


if __name__ == "__main__":
    main()
