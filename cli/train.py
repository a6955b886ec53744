"""`btc-train`: train BtcDet from a TOML config. Argument parsing only; the loop is btc_model.train."""

from __future__ import annotations

from pathlib import Path

import click
import torch

from btc_model.config import load_config
from btc_model.data.dataset import DataSources
from btc_model.train import default_workers, train
from cli.errors import Command


@click.command(cls=Command)
@click.option("--config", "config_path", required=True, type=click.Path(path_type=Path),
              help="TOML config file, or the name of a packaged one: kitti_car, kitti_3class, synth_tiny, waymo_vehicle.")
@click.option("--data-root", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="KITTI-layout root the gtdb's scans are under (required for KITTI). A Waymo gtdb holds its "
                   "scans: omit it, or pass the gtdb folder.")
@click.option("--gtdb", "gtdb_dir", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Directory with frames_/objects_<split>.parquet from btc-prep build-gtdb.")
@click.option("--shapes", "shapes_dir", default=None, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Directory with shapes_<split>.parquet from btc-prep assemble-shapes (default: own + mirrored points).")
@click.option("--split", default="train", show_default=True, help="The split to train on (Waymo: training).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for checkpoints and log.jsonl.")
@click.option("--resume", is_flag=True, help="Continue from OUT/latest.pt exactly where it stopped.")
@click.option("--device", default="cuda" if torch.cuda.is_available() else "cpu", show_default=True,
              help="Under torchrun, cuda means each process's own GPU, cuda:LOCAL_RANK.")
@click.option("--workers", default=None, type=click.IntRange(min=0),
              help="DataLoader processes; 0 loads in the training process. Default: the cores this process may use "
                   "(under torchrun its share) less one, at most 4. Any count gives the same results.")
@click.option("--threads", default=None, type=click.IntRange(min=1),
              help="torch CPU threads (default: torch's choice; 1 is fastest on a machine shared with other jobs).")
@click.option("--max-steps", default=None, type=click.IntRange(min=1), help="Stop after this many optimizer steps.")
def main(config_path, data_root, gtdb_dir, shapes_dir, split, out_dir, resume, device, workers, threads, max_steps):
    """Train BtcDet (under torchrun for several processes: DistributedDataParallel).

    SIGTERM and SIGINT stop it with the line `interrupted` and exit status 143 and 130; OUT/latest.pt stays the
    last checkpoint written, and --resume continues from it.
    """
    if threads:
        torch.set_num_threads(threads)
    config = load_config(config_path)
    result = train(config, DataSources(data_root, gtdb_dir, split, shapes_dir), out_dir, resume=resume,
                   device=device, workers=default_workers() if workers is None else workers, max_steps=max_steps)
    losses = ", ".join(f"{k} {v:.4f}" for k, v in sorted(result.last_losses.items()))
    click.echo(f"trained {result.state.step} steps ({result.state.epoch} epochs); last losses: {losses}")
    click.echo(f"checkpoint {result.checkpoint}, log {result.log}")
    if result.batchnorm_warning:
        click.echo(f"warning: {result.batchnorm_warning}", err=True)


if __name__ == "__main__":
    main()
