"""`btc-prep`: the data-preparation commands. Argument parsing only; the work is in btc_prep."""

from __future__ import annotations

import sys

import click

from btc_prep.errors import InputError


class _Group(click.Group):
    """Turns an InputError from any subcommand into one line on stderr and exit status 1."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except InputError as err:
            click.echo(f"error: {err}", err=True)
            sys.exit(1)


@click.group(cls=_Group)
@click.version_option(package_name="btcdet")
def main() -> None:
    """BtcDet data preparation: synth, build-gtdb, assemble-shapes, bake-labels, recover-shapes."""


if __name__ == "__main__":
    main()
