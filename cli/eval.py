"""`btc-eval`: KITTI AP of prediction label files against ground truth. Argument parsing only.

Exit status: 0 success, 1 bad input (one line on stderr naming file and line), 2 bad usage (click).
"""

from __future__ import annotations

import click

from btc_model.evaluation import CLASSES, evaluate, format_table, load_frames, write_json
from btc_model.evaluation.kitti import missing_message
from btc_model.evaluation.pr_plot import write_pr_png
from btc_model.viz import pyplot
from btc_prep.runtime import check_output_files
from cli.errors import Command


def _parse_classes(ctx: click.Context, param: click.Parameter, value: str) -> tuple[str, ...]:
    names = tuple(v.strip() for v in value.split(",") if v.strip())
    unknown = [n for n in names if n not in CLASSES]
    if unknown or not names:
        raise click.BadParameter(f"{', '.join(unknown) or 'empty'}: choose from {', '.join(CLASSES)}")
    return names


@click.command(cls=Command)
@click.option("--gt", "gt_dir", type=click.Path(file_okay=False), default=None,
              help="Ground-truth label_2 directory (15 fields per line).")
@click.option("--pred", "pred_dir", type=click.Path(file_okay=False), default=None,
              help="Prediction directory: one KITTI file per frame, 16 fields (score last).")
@click.option("--ids", "ids_file", type=click.Path(dir_okay=False), default=None,
              help="ImageSets file with the frame ids; default: every *.txt in --gt.")
@click.option("--allow-missing", is_flag=True,
              help="With --gt/--pred: evaluate a frame without a prediction file as a frame without detections "
                   "(listed on stderr) instead of stopping with an error.")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Instead of --gt/--pred: run this btc-train checkpoint over a split, write its predictions "
                   "to --out-dir and evaluate them (with proposal recall and, for models with Omega, the "
                   "occupancy metrics).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="With --checkpoint: a TOML config to use instead of the one saved in the checkpoint "
                   "(e.g. other NMS or score settings); the model part must match the weights.")
@click.option("--data-root", type=click.Path(file_okay=False), default=None, help="With --checkpoint.")
@click.option("--gtdb", "gtdb_dir", type=click.Path(file_okay=False), default=None, help="With --checkpoint.")
@click.option("--shapes", "shapes_dir", type=click.Path(file_okay=False), default=None,
              help="With --checkpoint: shapes tables for the occupancy labels (default: own + mirrored points).")
@click.option("--split", default="val", show_default=True, help="With --checkpoint.")
@click.option("--out-dir", type=click.Path(file_okay=False), default=None,
              help="With --checkpoint: where the KITTI prediction files go (default: next to the checkpoint).")
@click.option("--device", default="cpu", show_default=True, help="With --checkpoint.")
@click.option("--classes", default=",".join(CLASSES), show_default=True, callback=_parse_classes,
              help="Comma-separated subset of Car,Pedestrian,Cyclist.")
@click.option("--loose", is_flag=True, help="Also evaluate the loose overlaps (BEV/3D at 0.5 / 0.25 / 0.25).")
@click.option("--out-json", type=click.Path(dir_okay=False), default=None, help="Write every number as JSON.")
@click.option("--pr-png", type=click.Path(dir_okay=False), default=None, help="Write precision-recall curves (PNG).")
@click.version_option(package_name="btcdet")
def main(gt_dir, pred_dir, ids_file, allow_missing, checkpoint, config_path, data_root, gtdb_dir, shapes_dir, split,
         out_dir, device, classes, loose, out_json, pr_png) -> None:
    """Evaluate KITTI predictions with the official devkit's protocol (R11 and R40; bbox, BEV, 3D, AOS)."""
    overlap_sets = ("strict", "loose") if loose else ("strict",)
    if pr_png:
        pyplot(pr_png)  # a missing matplotlib is reported now, not after the evaluation
    if checkpoint:
        if gt_dir or pred_dir:
            raise click.UsageError("use either --checkpoint or --gt/--pred")
        if allow_missing:
            raise click.UsageError("--allow-missing goes with --gt/--pred, not --checkpoint")
        if not (data_root and gtdb_dir):
            raise click.UsageError("--checkpoint needs --data-root and --gtdb")
        check_output_files([out_json, pr_png], inputs=[checkpoint, data_root, gtdb_dir])
        # torch is imported only here: file-based evaluation stays numpy-only.
        from btc_model.infer import evaluate_checkpoint

        result = evaluate_checkpoint(checkpoint, data_root, gtdb_dir, split, shapes_dir=shapes_dir,
                                     config_path=config_path, out_dir=out_dir, device=device, classes=classes,
                                     overlap_sets=overlap_sets, progress=True)
    else:
        if not (gt_dir and pred_dir):
            raise click.UsageError("give --gt and --pred (or --checkpoint)")
        check_output_files([out_json, pr_png], inputs=[p for p in (gt_dir, pred_dir, ids_file) if p])
        frames = load_frames(gt_dir, pred_dir, ids_file, allow_missing=allow_missing)
        if frames.missing_predictions:
            click.echo(f"warning: {pred_dir}: {missing_message(frames.missing_predictions, len(frames.ids))} "
                       "(evaluated as frames without detections)", err=True)
        result = evaluate(frames.gt, frames.pred, classes=classes, overlap_sets=overlap_sets,
                          frame_ids=frames.ids, missing_predictions=frames.missing_predictions)
    click.echo(format_table(result), nl=False)
    if out_json:
        write_json(out_json, result)
    if pr_png:
        write_pr_png(pr_png, result)


if __name__ == "__main__":
    main()
