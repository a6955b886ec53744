"""`python -m cli.demo` (what `./run.sh demo` runs): the end-to-end job on generated data."""

from __future__ import annotations

from pathlib import Path

import click

from btc_model.config import load_config
from btc_model.demo import DEFAULT_CONFIG, DEMO_EPOCHS, DEMO_FRAMES, run_demo
from cli.errors import Command


@click.command(cls=Command)
@click.option("--out", "out_dir", default="demo_out", show_default=True, type=click.Path(file_okay=False, path_type=Path),
              help="Everything the job writes goes here (data, tables, checkpoints, predictions).")
@click.option("--frames", default=DEMO_FRAMES, show_default=True, type=click.IntRange(min=4),
              help="Synthetic frames to generate (half train, half val).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
@click.option("--epochs", default=DEMO_EPOCHS, show_default=True, type=click.IntRange(min=1),
              help="Training epochs (the tiny config's own 2 are for smoke runs).")
@click.option("--config", "config_path", default=str(DEFAULT_CONFIG), show_default=True,
              type=click.Path(dir_okay=False, path_type=Path))
def main(out_dir: Path, frames: int, seed: int, epochs: int, config_path: Path) -> None:
    """synth -> build-gtdb -> assemble-shapes -> bake-labels -> btc-train -> evaluation, then the AP table."""
    result = run_demo(out_dir, frames=frames, seed=seed, epochs=epochs, config=load_config(config_path), log=click.echo)
    click.echo(result.format(), nl=False)


if __name__ == "__main__":
    main()
