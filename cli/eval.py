"""`btc-eval`: KITTI AP of prediction label files against ground truth, or (--dataset waymo) the Waymo AP / APH
of a detections table against a Waymo gtdb split. Argument parsing only.

Exit status: 0 success, 1 bad input (one line on stderr naming file and line), 2 bad usage (click).
"""

from __future__ import annotations

import click

from btc_model.evaluation import CLASSES, evaluate, format_table, load_frames, write_json
from btc_model.evaluation.kitti import list_ids, missing_message
from btc_model.evaluation.pr_plot import write_pr_png
from btc_model.evaluation.waymo import evaluate_waymo, load_waymo
from btc_model.viz import pyplot
from btc_prep.runtime import check_output_files
from btc_prep.waymo.frame import WAYMO_CLASSES
from cli.errors import Command


def _parse_classes(value: str | None, known: tuple[str, ...]) -> tuple[str, ...]:
    if value is None:
        return known
    names = tuple(v.strip() for v in value.split(",") if v.strip())
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise click.BadParameter(f"{', '.join(unknown) or 'empty'}: choose from {', '.join(known)}",
                                 param_hint="'--classes'")
    return names


# Options of the KITTI evaluation that mean nothing for --dataset waymo.
_KITTI_ONLY = ("gt_dir", "ids_file", "data_root", "shapes_dir", "loose", "pr_png")


@click.command(cls=Command)
@click.option("--dataset", type=click.Choice(["kitti", "waymo"]), default="kitti", show_default=True,
              help="waymo: the official Waymo metric (AP / APH, LEVEL_1 / LEVEL_2, per range) of --pred, a "
                   "detections Parquet table in the vehicle frame, against the --gtdb tables of --split.")
@click.option("--gt", "gt_dir", type=click.Path(file_okay=False), default=None,
              help="Ground-truth label_2 directory (15 fields per line).")
@click.option("--pred", "pred_dir", type=click.Path(), default=None,
              help="Prediction directory: one KITTI file per frame, 16 fields (score last). With --dataset "
                   "waymo: a detections table (frame_id, class, score, x, y, z, l, w, h, yaw; metadata frame_ids).")
@click.option("--ids", "ids_file", type=click.Path(dir_okay=False), default=None,
              help="ImageSets file with the frame ids; default: every *.txt in --gt.")
@click.option("--allow-missing", is_flag=True,
              help="With --gt/--pred: evaluate a frame without a prediction file as a frame without detections "
                   "(listed on stderr) instead of stopping with an error. With --dataset waymo: the same for "
                   "split frames missing from the table's frame_ids.")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Instead of --gt/--pred: run this btc-train checkpoint over a split, write its predictions "
                   "to --out-dir and evaluate them (KITTI: with proposal recall and, for models with Omega, the "
                   "occupancy metrics; waymo: on --gtdb, no --data-root).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="With --checkpoint: a TOML config to use instead of the one saved in the checkpoint "
                   "(e.g. other NMS or score settings); the model part must match the weights.")
@click.option("--data-root", type=click.Path(file_okay=False), default=None, help="With --checkpoint.")
@click.option("--gtdb", "gtdb_dir", type=click.Path(file_okay=False), default=None,
              help="With --checkpoint, or the ground truth of --dataset waymo.")
@click.option("--shapes", "shapes_dir", type=click.Path(file_okay=False), default=None,
              help="With --checkpoint: shapes tables for the occupancy labels (default: own + mirrored points).")
@click.option("--split", default=None,
              help="With --checkpoint (default val), or the --gtdb split of --dataset waymo (default validation).")
@click.option("--out-dir", type=click.Path(file_okay=False), default=None,
              help="With --checkpoint: where the KITTI prediction files, or with --dataset waymo the detections "
                   "table detections_<split>.parquet, go (default: next to the checkpoint).")
@click.option("--device", default="cpu", show_default=True, help="With --checkpoint.")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="With --checkpoint: processes that build the samples while the model runs (default: the usable "
                   "CPUs less one, at most 8; 0 builds them in the main process). The results do not depend on it.")
@click.option("--classes", default=None,
              help=f"Comma-separated subset of {','.join(CLASSES)} (default: all), or with --dataset waymo of "
                   f"{','.join(WAYMO_CLASSES)}.")
@click.option("--loose", is_flag=True, help="Also evaluate the loose overlaps (BEV/3D at 0.5 / 0.25 / 0.25).")
@click.option("--out-json", type=click.Path(dir_okay=False), default=None, help="Write every number as JSON.")
@click.option("--pr-png", type=click.Path(dir_okay=False), default=None, help="Write precision-recall curves (PNG).")
@click.version_option(package_name="btcdet")
@click.pass_context
def main(ctx, dataset, gt_dir, pred_dir, ids_file, allow_missing, checkpoint, config_path, data_root, gtdb_dir,
         shapes_dir, split, out_dir, device, workers, classes, loose, out_json, pr_png) -> None:
    """Evaluate KITTI predictions with the official devkit's protocol (R11 and R40; bbox, BEV, 3D, AOS), or
    Waymo detections with the official Waymo metric (--dataset waymo)."""
    if dataset == "waymo":
        _waymo(ctx, pred_dir, gtdb_dir, split or "validation", _parse_classes(classes, WAYMO_CLASSES), allow_missing,
               out_json, checkpoint, config_path, out_dir, device, workers)
        return
    classes = _parse_classes(classes, CLASSES)
    split = split or "val"
    if pred_dir is not None:
        # a directory, as before --dataset waymo made --pred a file too
        click.Path(file_okay=False).convert(pred_dir, _param(ctx, "pred_dir"), ctx)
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
        from btc_model.infer import default_workers, evaluate_checkpoint

        result = evaluate_checkpoint(checkpoint, data_root, gtdb_dir, split, shapes_dir=shapes_dir,
                                     config_path=config_path, out_dir=out_dir, device=device,
                                     classes=classes if _given(ctx, "classes") else None,
                                     overlap_sets=overlap_sets, progress=True,
                                     workers=default_workers() if workers is None else workers)
    else:
        if not (gt_dir and pred_dir):
            raise click.UsageError("give --gt and --pred (or --checkpoint)")
        if workers is not None:
            raise click.UsageError("--workers goes with --checkpoint")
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


def _param(ctx: click.Context, name: str) -> click.Parameter:
    return next(p for p in ctx.command.params if p.name == name)


def _given(ctx: click.Context, name: str) -> bool:
    """Whether the option was on the command line (not its default)."""
    return ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE


def _waymo(ctx: click.Context, pred_path, gtdb_dir, split, classes, allow_missing, out_json, checkpoint, config_path,
           out_dir, device, workers) -> None:
    given = [_param(ctx, name).opts[0] for name in _KITTI_ONLY if _given(ctx, name)]
    if given:
        raise click.UsageError(f"{', '.join(given)}: not an option of --dataset waymo")
    if checkpoint:
        if pred_path or allow_missing:
            raise click.UsageError("use either --checkpoint or --pred (with --allow-missing)")
        if not gtdb_dir:
            raise click.UsageError("--dataset waymo --checkpoint needs --gtdb")
        check_output_files([out_json], inputs=[gtdb_dir, checkpoint])
        # torch is imported only here: file-based evaluation stays numpy-only.
        from btc_model.infer import default_workers, evaluate_waymo_checkpoint

        report, written = evaluate_waymo_checkpoint(checkpoint, gtdb_dir, split, out_dir=out_dir,
                                                    config_path=config_path, device=device,
                                                    classes=classes if _given(ctx, "classes") else None,
                                                    progress=True,
                                                    workers=default_workers() if workers is None else workers)
        click.echo(f"detections: {written}", err=True)
    else:
        if config_path or out_dir or workers is not None or \
                ctx.get_parameter_source("device") == click.core.ParameterSource.COMMANDLINE:
            raise click.UsageError("--config, --out-dir, --device and --workers go with --checkpoint")
        if not (gtdb_dir and pred_path):
            raise click.UsageError("--dataset waymo needs --gtdb and --pred (or --checkpoint)")
        check_output_files([out_json], inputs=[gtdb_dir, pred_path])
        inputs = load_waymo(gtdb_dir, split, pred_path, allow_missing=allow_missing)
        if inputs.missing_predictions:
            click.echo(f"warning: {pred_path}: no entry in frame_ids for {len(inputs.missing_predictions)} of "
                       f"{len(inputs.gt)} frames: {list_ids(inputs.missing_predictions)} (evaluated as frames "
                       "without detections)", err=True)
        report = evaluate_waymo(inputs.gt, inputs.pred, classes=classes,
                                missing_predictions=inputs.missing_predictions)
    click.echo(report.format(), nl=False)
    if out_json:
        report.write_json(out_json)


if __name__ == "__main__":
    main()
