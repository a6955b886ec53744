"""`btc-eval`: KITTI AP of prediction label files against ground truth. Argument parsing only.

Exit status: 0 success, 1 bad input (one line on stderr naming file and line), 2 bad usage (click).
"""

from __future__ import annotations

import sys

import click

from btc_model.evaluation import CLASSES, evaluate, format_table, load_frames, write_json
from btc_model.evaluation.pr_plot import write_pr_png
from btc_prep.errors import InputError


def _parse_classes(ctx: click.Context, param: click.Parameter, value: str) -> tuple[str, ...]:
    names = tuple(v.strip() for v in value.split(",") if v.strip())
    unknown = [n for n in names if n not in CLASSES]
    if unknown or not names:
        raise click.BadParameter(f"{', '.join(unknown) or 'empty'}: choose from {', '.join(CLASSES)}")
    return names


@click.command()
@click.option("--gt", "gt_dir", required=True, type=click.Path(file_okay=False),
              help="Ground-truth label_2 directory (15 fields per line).")
@click.option("--pred", "pred_dir", required=True, type=click.Path(file_okay=False),
              help="Prediction directory: one KITTI file per frame, 16 fields (score last).")
@click.option("--ids", "ids_file", type=click.Path(dir_okay=False), default=None,
              help="ImageSets file with the frame ids; default: every *.txt in --gt.")
@click.option("--classes", default=",".join(CLASSES), show_default=True, callback=_parse_classes,
              help="Comma-separated subset of Car,Pedestrian,Cyclist.")
@click.option("--loose", is_flag=True, help="Also evaluate the loose overlaps (BEV/3D at 0.5 / 0.25 / 0.25).")
@click.option("--out-json", type=click.Path(dir_okay=False), default=None, help="Write every number as JSON.")
@click.option("--pr-png", type=click.Path(dir_okay=False), default=None, help="Write precision-recall curves (PNG).")
@click.version_option(package_name="btcdet")
def main(gt_dir: str, pred_dir: str, ids_file: str | None, classes: tuple[str, ...], loose: bool,
         out_json: str | None, pr_png: str | None) -> None:
    """Evaluate KITTI predictions with the official devkit's protocol (R11 and R40; bbox, BEV, 3D, AOS)."""
    try:
        frames = load_frames(gt_dir, pred_dir, ids_file)
        result = evaluate(frames.gt, frames.pred, classes=classes,
                          overlap_sets=("strict", "loose") if loose else ("strict",),
                          frame_ids=frames.ids, missing_predictions=frames.missing_predictions)
    except InputError as err:
        click.echo(f"error: {err}", err=True)
        sys.exit(1)
    click.echo(format_table(result), nl=False)
    if out_json:
        write_json(out_json, result)
    if pr_png:
        write_pr_png(pr_png, result)


if __name__ == "__main__":
    main()
