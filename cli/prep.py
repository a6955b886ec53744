"""`btc-prep`: the data-preparation commands. Argument parsing only; the work is in btc_prep."""

from __future__ import annotations

from pathlib import Path

import click

from btc_prep.gtdb import DATASETS, GtdbConfig, Shard, build_gtdb
from btc_prep.waymo.frame import LASER_NAMES
from btc_prep.waymo.gtdb import WaymoGtdbConfig, build_waymo_gtdb
from btc_prep.waymo.reader import ReaderConfig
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
@click.option("--dataset", type=click.Choice(DATASETS), default="kitti", show_default=True,
              help="kitti: a KITTI-layout root. waymo: a Waymo Open Dataset v2 root (ROOT/SPLIT/COMPONENT/*.parquet).")
@click.option("--data-root", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="KITTI-layout root holding ImageSets/ and training/, or the Waymo v2 root.")
@click.option("--split", default=None,
              help="KITTI: ImageSets/<split>.txt to read (default train). Waymo: training or validation "
                   "(default training).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for frames_<split>.parquet and objects_<split>.parquet (Waymo: and scans_<split>/).")
@click.option("--classes", default=None, help="Comma-separated label classes to keep (default: all but DontCare; "
                                              "Waymo: Vehicle,Pedestrian,Cyclist).")
@click.option("--mirror-classes", default=None,
              help="Classes whose points are mirrored across the box's mid-plane (default Car,Cyclist; Waymo: "
                   "Vehicle,Cyclist).")
@click.option("--mirror-tolerance", default=0.05, show_default=True, type=float,
              help="Mirrored points closer than this (m) to an observed point are dropped.")
@click.option("--velodyne-dir", default="velodyne", show_default=True,
              type=click.Choice(["velodyne", "velodyne_reduced"]), help="KITTI only.")
@click.option("--lasers", default=None,
              help="Waymo: comma-separated lidars to read, by name (TOP,FRONT,SIDE_LEFT,SIDE_RIGHT,REAR; default all).")
@click.option("--first-return-only", is_flag=True, help="Waymo: drop each lidar's second return.")
@click.option("--keep-nlz", is_flag=True, help="Waymo: keep points flagged in no-label zones.")
@click.option("--every", default=1, show_default=True, type=click.IntRange(min=1),
              help="Waymo: keep every k-th frame of each segment (OpenPCDet's training subset: 5).")
@click.option("--shard", default=None, help="Waymo: K/N, build shard K of N (every N-th segment of the sorted list).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
def build_gtdb_cmd(dataset, data_root, split, out_dir, classes, mirror_classes, mirror_tolerance, velodyne_dir,
                   lasers, first_return_only, keep_nlz, every, shard, workers):
    """Build the ground-truth object database (Parquet) of one split."""
    if dataset == "waymo":
        if velodyne_dir != "velodyne":
            raise click.UsageError("--velodyne-dir applies to --dataset kitti only")
        defaults = WaymoGtdbConfig()
        config = WaymoGtdbConfig(classes=csv_list(classes) if classes else defaults.classes,
                                 mirror_classes=csv_list(mirror_classes) if mirror_classes else defaults.mirror_classes,
                                 mirror_tolerance=mirror_tolerance)
        reader = ReaderConfig(lasers=_laser_ids(lasers) if lasers else ReaderConfig().lasers,
                              second_return=not first_return_only, nlz_filter=not keep_nlz, every=every)
        summary = build_waymo_gtdb(data_root, split or "training", out_dir, config, reader,
                                   shard=Shard.parse(shard) if shard else None, workers=workers, progress=True)
    else:
        if lasers or first_return_only or keep_nlz or every != 1 or shard:
            raise click.UsageError("--lasers, --first-return-only, --keep-nlz, --every and --shard apply to "
                                   "--dataset waymo only")
        defaults_k = GtdbConfig()
        config_k = GtdbConfig(
            classes=csv_list(classes) if classes else defaults_k.classes,
            mirror_classes=csv_list(mirror_classes) if mirror_classes else defaults_k.mirror_classes,
            mirror_tolerance=mirror_tolerance,
            velodyne_dir=velodyne_dir,
        )
        summary = build_gtdb(data_root, split or "train", out_dir, config_k, workers=workers, progress=True)
    click.echo(summary.format())


def _laser_ids(text: str) -> tuple[int, ...]:
    ids = {name: k for k, name in LASER_NAMES.items()}
    unknown = [n for n in csv_list(text) if n.upper() not in ids]
    if unknown:
        raise click.BadParameter(f"unknown lidar {unknown[0]!r}; expected {', '.join(ids)}", param_hint="--lasers")
    return tuple(ids[n.upper()] for n in csv_list(text))


for command in (synth, assemble_shapes_cmd, bake_labels_cmd, recover_shapes_cmd):
    main.add_command(command)


if __name__ == "__main__":
    main()
