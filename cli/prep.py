"""`btc-prep`: the data-preparation commands. Argument parsing only; the work is in btc_prep."""

from __future__ import annotations

from pathlib import Path

import click

from btc_prep.gtdb import GtdbConfig, build_gtdb
from cli.errors import Group
from cli.options import csv_list
from cli.labels_cmd import bake_labels_cmd, recover_shapes_cmd
from cli.shapes_cmd import assemble_shapes_cmd
from cli.synth_cmd import synth


@click.group(cls=Group)
@click.version_option(package_name="btcdet")
def main() -> None:
    """BtcDet data preparation: synth, build-gtdb, assemble-shapes, bake-labels, recover-shapes."""


@main.command("build-gtdb")
@click.option("--data-root", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="KITTI-layout root holding ImageSets/ and training/.")
@click.option("--split", default="train", show_default=True, help="ImageSets/<split>.txt to read.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for frames_<split>.parquet and objects_<split>.parquet.")
@click.option("--classes", default=None, help="Comma-separated label classes to keep (default: all but DontCare).")
@click.option("--mirror-classes", default="Car,Cyclist", show_default=True,
              help="Classes whose points are mirrored across the box's mid-plane.")
@click.option("--mirror-tolerance", default=0.05, show_default=True, type=float,
              help="Mirrored points closer than this (m) to an observed point are dropped.")
@click.option("--velodyne-dir", default="velodyne", show_default=True,
              type=click.Choice(["velodyne", "velodyne_reduced"]))
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
def build_gtdb_cmd(data_root, split, out_dir, classes, mirror_classes, mirror_tolerance, velodyne_dir, workers):
    """Build the ground-truth object database (Parquet) of one split."""
    defaults = GtdbConfig()
    config = GtdbConfig(
        classes=csv_list(classes) if classes else defaults.classes,
        mirror_classes=csv_list(mirror_classes),
        mirror_tolerance=mirror_tolerance,
        velodyne_dir=velodyne_dir,
    )
    summary = build_gtdb(data_root, split, out_dir, config, workers=workers, progress=True)
    click.echo(summary.format())



for command in (synth, assemble_shapes_cmd, bake_labels_cmd, recover_shapes_cmd):
    main.add_command(command)


if __name__ == "__main__":
    main()
