"""`btc-prep assemble-shapes`: approximate complete object shapes from the GT database (docs/shapes.md)."""

from __future__ import annotations

from pathlib import Path

import click

from btc_prep.heuristic import CLASS_WEIGHTS, PaperHeuristic, ShapeConfig
from btc_prep.shapes import assemble_shapes
from btc_prep.shapes_released import ReleasedHeuristic
from cli.errors import Command
from cli.options import csv_list

_D = ShapeConfig()
_WEIGHTS = ", ".join(f"{c} alpha {a:g} beta {b:g}" for c, (a, b) in CLASS_WEIGHTS.items())



@click.command("assemble-shapes", cls=Command)
@click.option("--gtdb", "gtdb_dir", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Directory with objects_train.parquet (the source pool) and objects_<split>.parquet.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for shapes_<split>.parquet.")
@click.option("--targets", default=None,
              help="Comma-separated splits whose objects get a shape (default: train,val for KITTI, "
                   "training,validation for Waymo; sources are always the training split).")
@click.option("--classes", default=None,
              help="Comma-separated classes (default: those of Car,Pedestrian,Cyclist that a KITTI gtdb holds, of "
                   "Vehicle,Pedestrian,Cyclist for Waymo).")
@click.option("--heuristic", default="paper", show_default=True, type=click.Choice(["paper", "released"]),
              help="paper: summed half-Chamfer, size IoU, new voxels, top-3. released: the authors' code.")
@click.option("--alpha", type=float, default=None,
              help="Weight of the size-IoU term, all classes (paper; default per class: " + _WEIGHTS + ").")
@click.option("--beta", type=float, default=None,
              help="Numerator of the new-voxel term, all classes (paper: per class as for --alpha; "
                   "released: 50/5/5).")
@click.option("--voxel-size", type=click.FloatRange(min=0, min_open=True), default=None,
              help=f"Voxel edge in metres (paper: 3-D, {_D.voxel_size}; released: BEV cell, 0.16).")
@click.option("--topk", type=click.IntRange(min=1), default=None,
              help=f"Candidates per target by size IoU (paper: {_D.topk}; released: 800).")
@click.option("--no-prefilter", is_flag=True, help="Score every source (exhaustive; slow at KITTI scale).")
@click.option("--min-points", type=click.IntRange(min=0), default=None,
              help=f"Least own LiDAR points of a source (paper; {_D.min_points}). Released: BEV cells, 80/5/5.")
@click.option("--num-sources", type=click.IntRange(min=1), default=_D.num_sources, show_default=True,
              help="k of the paper's top-k (the released heuristic uses its own rounds).")
@click.option("--fit", type=click.Choice(["clip", "none"]), default=None,
              help="clip: borrow only points inside A's box (paper default); none: B's points as they are "
                   "(released default).")
@click.option("--chamfer-reduce", type=click.Choice(["sum", "mean"]), default=_D.chamfer_reduce,
              show_default=True, help="Half-Chamfer summed over A's points (paper) or averaged.")
@click.option("--ground-clearance", type=click.FloatRange(min=0), default=None,
              help="Ignore points below -h/2 + this (m) for matching and borrowing (paper 0; released 0.15).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--chunk-size", default=64, show_default=True, type=click.IntRange(min=1),
              help="Targets per resumable work unit.")
@click.option("--quiet", is_flag=True, help="No progress bar or summary.")
def assemble_shapes_cmd(gtdb_dir, out_dir, targets, classes, heuristic, alpha, beta, voxel_size, topk, no_prefilter,
                        min_points, num_sources, fit, chamfer_reduce, ground_clearance, workers, chunk_size, quiet):
    """Pick the best source objects for every target object and write the assembled shapes S-bar."""
    if no_prefilter and topk is not None:
        raise click.UsageError("--topk and --no-prefilter exclude each other")
    if heuristic == "paper":
        config = ShapeConfig(
            alpha=alpha, beta=beta,
            voxel_size=voxel_size or _D.voxel_size, topk=None if no_prefilter else (topk or _D.topk),
            min_points=_D.min_points if min_points is None else min_points, num_sources=num_sources,
            fit=fit or _D.fit, chamfer_reduce=chamfer_reduce,
            ground_clearance=_D.ground_clearance if ground_clearance is None else ground_clearance)
        rule = PaperHeuristic(config)
    else:
        if alpha is not None or chamfer_reduce != _D.chamfer_reduce or num_sources != _D.num_sources:
            raise click.UsageError("--alpha, --chamfer-reduce and --num-sources apply to --heuristic paper only")
        rule = ReleasedHeuristic(no_prefilter=no_prefilter, beta=beta, cell_size=voxel_size, min_cells=min_points,
                                 fit=fit, ground_clearance=ground_clearance, topk=topk)
    summaries = assemble_shapes(gtdb_dir, out_dir, rule, targets=None if targets is None else csv_list(targets),
                                classes=None if classes is None else csv_list(classes),
                                workers=workers, chunk_size=chunk_size, progress=not quiet)
    if not quiet:
        for s in summaries:
            reused = f", {s.chunks_reused} chunks reused" if s.chunks_reused else ""
            click.echo(f"{s.split}: {s.targets} targets, {s.with_sources} with sources, "
                       f"{s.borrowed_points} borrowed points{reused} -> {s.path}")
