"""`btc-prep bake-labels` and `btc-prep recover-shapes`: occupancy labels and the shape-miss recovery
experiment (docs/occupancy.md)."""

from __future__ import annotations

from pathlib import Path

import click

from btc_prep.labels import DELTA_MODES, LabelConfig, bake_labels
from btc_prep.recover import PAPER_MODES, parse_mode, recover_split
from btc_prep.spherical import RegionConfig, SphericalGrid
from cli.errors import Command
from cli.options import csv_list

_R = RegionConfig()



_DATA_ROOT = click.option("--data-root", type=click.Path(exists=True, file_okay=False, path_type=Path),
                          help="KITTI-layout root the gtdb frames table points into (required for KITTI). A Waymo "
                               "gtdb holds its scans: omit it, or pass the gtdb folder.")
_GTDB = click.option("--gtdb", "gtdb_dir", required=True,
                     type=click.Path(exists=True, file_okay=False, path_type=Path),
                     help="Directory with frames_<split>.parquet and objects_<split>.parquet (build-gtdb).")
_SHAPES = click.option("--shapes", "shapes_dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
                       help="Directory with shapes_<split>.parquet (assemble-shapes); without it, or for objects "
                            "it lacks, S-bar = the object's own + mirrored points.")
_SPLIT = click.option("--split", required=True)
_GRID = click.option("--grid", "grid_name", type=click.Choice(["kitti", "waymo"]), default="kitti", show_default=True)
_WORKERS = click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
_QUIET = click.option("--quiet", is_flag=True, help="No progress bar or summary.")


@click.command("bake-labels", cls=Command)
@_DATA_ROOT
@_GTDB
@_SHAPES
@_SPLIT
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for labels_<split>.parquet.")
@_GRID
@click.option("--classes", default=None,
              help="Comma-separated classes whose boxes are labelled (default: Car,Pedestrian,Cyclist for KITTI, "
                   "Vehicle,Pedestrian,Cyclist for Waymo).")
@click.option("--delta", type=click.FloatRange(0, 1), default=0.2, show_default=True, help="w_v of Eq. 8.")
@click.option("--delta-mode", type=click.Choice(DELTA_MODES), default="shape_miss", show_default=True,
              help="shape_miss: in-box / S-bar voxels the scan does not show (paper); borrowed: positives from "
                   "borrowed points only; code: in-box negatives (released code).")
@click.option("--sm-neighbourhood", type=click.IntRange(min=1), default=_R.sm_neighbourhood, show_default=True,
              help="Half-width k of the (2k+1)^2 range-view window for R_SM.")
@click.option("--sm-min-neighbours", type=click.IntRange(min=1), default=_R.sm_min_neighbours, show_default=True,
              help="Rays with a return in the window that make an empty ray signal miss.")
@click.option("--ground-cut", is_flag=True, help="Released code's height filter on the region (off by default).")
@click.option("--surface-band", is_flag=True, help="Released code's band behind observed surfaces (off by default).")
@_WORKERS
@_QUIET
def bake_labels_cmd(data_root, gtdb_dir, shapes_dir, split, out_dir, grid_name, classes, delta, delta_mode,
                    sm_neighbourhood, sm_min_neighbours, ground_cut, surface_band, workers, quiet):
    """Compute R_OC, R_SM, O_S-bar and w_v for every frame of a split and write them to Parquet."""
    region = RegionConfig(sm_neighbourhood=sm_neighbourhood, sm_min_neighbours=sm_min_neighbours,
                          ground_cut=ground_cut, surface_band=surface_band)
    config = LabelConfig(delta=delta, delta_mode=delta_mode, region=region)
    summary = bake_labels(data_root, gtdb_dir, split, out_dir, shapes_dir=shapes_dir,
                          grid=SphericalGrid.named(grid_name), config=config, classes=csv_list(classes) if classes else None,
                          workers=workers, progress=not quiet)
    if not quiet:
        click.echo(summary.format())


def _check_mode(ctx: click.Context, param: click.Parameter, value: str) -> str:
    try:
        parse_mode(value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None
    return value


@click.command("recover-shapes", cls=Command)
@_DATA_ROOT
@_GTDB
@_SHAPES
@_SPLIT
@click.option("--out", "out_root", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Root of the KITTI-layout copy.")
@click.option("--mode", required=True, callback=_check_mode,
              help=f"Kinds of shape-miss region to fill, '+'-joined: {', '.join(PAPER_MODES)} (paper), or any "
                   "combination of eo, sm, so.")
@click.option("--classes", default="Car", show_default=True, help="Comma-separated classes whose shapes are added.")
@_GRID
@_WORKERS
@_QUIET
def recover_shapes_cmd(data_root, gtdb_dir, shapes_dir, split, out_root, mode, classes, grid_name, workers, quiet):
    """Write a copy of a split whose scans gain S-bar points in the chosen shape-miss regions."""
    summary = recover_split(data_root, gtdb_dir, split, out_root, mode, shapes_dir=shapes_dir,
                            classes=csv_list(classes), grid=SphericalGrid.named(grid_name), workers=workers,
                            progress=not quiet)
    if not quiet:
        click.echo(summary.format())
