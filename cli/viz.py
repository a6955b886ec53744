"""`btc-viz`: figures of a trained model per frame (bird's-eye view of its detections with P(O_S), camera view,
occlusion view of a few objects) and the PR curves of a btc-eval JSON. Argument parsing only; the work is
btc_model.detect, btc_model.viz and btc_model.viz_occlusion.

Exit status: 0 success, 1 bad input (one line on stderr naming the file), 2 bad usage (click).
"""

from __future__ import annotations

from pathlib import Path

import click

from btc_model.data.dataset import DataSources
from btc_model.detect import VIEWS, OcclusionView, visualize_frames
from btc_model.evaluation.pr_plot import curves_from_json
from btc_model.train import model_from_checkpoint
from cli.detect import frames_from_options, input_options
from cli.errors import Command


@click.command(cls=Command)
@click.option("--checkpoint", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A btc-train checkpoint: draw its detections on the frames given by the input options.")
@input_options
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Draw only the first N frames.")
@click.option("--view", "views", type=click.Choice(VIEWS), multiple=True, default=VIEWS[:2], show_default=True,
              help="Which figures per frame (repeat the option for several); occlusion needs --data-root and "
                   "--gtdb.")
@click.option("--min-score", type=click.FloatRange(0, 1), default=None,
              show_default="the checkpoint's model.roi.score_threshold",
              help="Leave boxes scoring below this out of the bird's-eye and camera views.")
@click.option("--gtdb", "gtdb_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="With --view occlusion: the GT database of --split (objects and their points).")
@click.option("--shapes", "shapes_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="With --view occlusion: assemble-shapes output for the label shapes (default: each object's own "
                   "and mirrored points).")
@click.option("--objects", type=click.IntRange(min=1), default=3, show_default=True,
              help="With --view occlusion: draw the N objects with most points per frame.")
@click.option("--occupancy-threshold", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="With --view occlusion: Omega's voxels with P(O_S) at or above this are drawn as occupied.")
@click.option("--eval-json", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A btc-eval --out-json file: also draw its precision-recall curves (OUT/pr_curves.png).")
@click.option("--overlap-set", type=click.Choice(["strict", "loose"]), default="strict", show_default=True,
              help="With --eval-json: which overlap set's curves.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for the PNG files.")
@click.version_option(package_name="btcdet")
def main(checkpoint, data_root, split, subset, scans_dir, calib_file, device, batch_size, limit, views, min_score,
         gtdb_dir, shapes_dir, objects, occupancy_threshold, eval_json, overlap_set, out_dir) -> None:
    """Draw per frame OUT/<frame>_bev.png (points, ground truth when labelled, predictions with scores, fused
    occupancy P(O_S)), OUT/<frame>_camera.png (boxes on image_2, when present) and, with --view occlusion,
    OUT/<frame>_occlusion.png (per object: its points, the R_OC / R_SM voxels of its box and Omega's occupied
    voxels, beside its label shape); with --eval-json also OUT/pr_curves.png."""
    if checkpoint is None and eval_json is None:
        raise click.UsageError("give --checkpoint (with --data-root or --scans) and/or --eval-json")
    if checkpoint is None and (data_root or scans_dir):
        raise click.UsageError("--data-root / --scans need --checkpoint")
    if "occlusion" in views and (gtdb_dir is None or data_root is None):
        raise click.UsageError("--view occlusion needs --data-root and --gtdb (the objects and shapes of --split)")
    ctx = click.get_current_context()
    stray = [f"--{name.removesuffix('_dir').replace('_', '-')}" for name in ("gtdb_dir", "shapes_dir", "objects",
                                                                            "occupancy_threshold")
             if ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE]
    if stray and "occlusion" not in views:
        raise click.UsageError(f"{', '.join(stray)}: only for --view occlusion")
    frames = frames_from_options(data_root, split, subset, scans_dir, calib_file) if checkpoint else []
    curves = curves_from_json(eval_json, overlap_set) if eval_json else None
    model = model_from_checkpoint(checkpoint, device) if checkpoint else None
    inputs = [p for p in (checkpoint, eval_json) if p is not None]
    occlusion = OcclusionView(DataSources(data_root, gtdb_dir, split, shapes_dir), objects, occupancy_threshold) \
        if "occlusion" in views else None
    written = visualize_frames(model, frames[:limit], out_dir, curves, device=device, batch_size=batch_size,
                               progress=True, inputs=inputs, views=views, min_score=min_score, occlusion=occlusion)
    click.echo(f"{len(written)} figures in {out_dir}\n", nl=False)


if __name__ == "__main__":
    main()
