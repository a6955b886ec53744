"""`btc-viz`: figures of a trained model's detections per frame (bird's-eye view with P(O_S), camera view) and
the PR curves of a btc-eval JSON. Argument parsing only; the work is btc_model.detect and btc_model.viz.

Exit status: 0 success, 1 bad input (one line on stderr naming the file), 2 bad usage (click).
"""

from __future__ import annotations

from pathlib import Path

import click

from btc_model.detect import visualize_frames
from btc_model.evaluation.pr_plot import curves_from_json
from btc_model.train import model_from_checkpoint
from cli.detect import frames_from_options, input_options
from cli.errors import Command


@click.command(cls=Command)
@click.option("--checkpoint", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A btc-train checkpoint: draw its detections on the frames given by the input options.")
@input_options
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Draw only the first N frames.")
@click.option("--eval-json", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A btc-eval --out-json file: also draw its precision-recall curves (OUT/pr_curves.png).")
@click.option("--overlap-set", type=click.Choice(["strict", "loose"]), default="strict", show_default=True,
              help="With --eval-json: which overlap set's curves.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for the PNG files.")
@click.version_option(package_name="btcdet")
def main(checkpoint, data_root, split, subset, scans_dir, calib_file, device, batch_size, limit, eval_json,
         overlap_set, out_dir) -> None:
    """Draw per frame OUT/<frame>_bev.png (points, ground truth when labelled, predictions with scores, fused
    occupancy P(O_S)) and OUT/<frame>_camera.png (boxes on image_2, when present); with --eval-json also
    OUT/pr_curves.png."""
    if checkpoint is None and eval_json is None:
        raise click.UsageError("give --checkpoint (with --data-root or --scans) and/or --eval-json")
    if checkpoint is None and (data_root or scans_dir):
        raise click.UsageError("--data-root / --scans need --checkpoint")
    frames = frames_from_options(data_root, split, subset, scans_dir, calib_file) if checkpoint else []
    curves = curves_from_json(eval_json, overlap_set) if eval_json else None
    model = model_from_checkpoint(checkpoint, device) if checkpoint else None
    inputs = [p for p in (checkpoint, eval_json) if p is not None]
    written = visualize_frames(model, frames[:limit], out_dir, curves, device=device, batch_size=batch_size,
                               progress=True, inputs=inputs)
    click.echo(f"{len(written)} figures in {out_dir}\n", nl=False)


if __name__ == "__main__":
    main()
