"""The one error boundary of every command: bad input and OS failures become `error: PATH[:LINE]: reason` on
stderr and exit status 1, with no traceback. `--debug` (or BTCDET_DEBUG=1) lets the exception through."""

from __future__ import annotations

import errno
import os
import sys

import click

from btc_prep.errors import InputError

DEBUG_ENV = "BTCDET_DEBUG"
_META_KEY = "btcdet.debug"


def _set_debug(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    if value:
        ctx.meta[_META_KEY] = True


def _debug_option() -> click.Option:
    return click.Option(["--debug"], is_flag=True, expose_value=False, is_eager=True, callback=_set_debug,
                        help=f"Show the full traceback of an error (also: {DEBUG_ENV}=1).")


def error_line(err: BaseException) -> str | None:
    """The one-line message for an error the boundary handles, None for anything else (a bug: traceback)."""
    if isinstance(err, InputError):
        return str(err)
    if isinstance(err, OSError):
        reason = err.strerror or str(err)
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            reason += " (outputs of earlier runs are untouched; free space and run again)"
        where = err.filename
        if err.filename2 is not None:
            where = f"{err.filename} -> {err.filename2}"
        return f"{where}: {reason}" if where is not None else reason
    return None


def _guarded(ctx: click.Context, call):
    try:
        return call()
    except (InputError, OSError) as err:
        if ctx.meta.get(_META_KEY) or os.environ.get(DEBUG_ENV, "") not in ("", "0"):
            raise
        click.echo(f"error: {error_line(err)}", err=True)
        sys.exit(1)


class Command(click.Command):
    """A click command behind the error boundary, with a --debug flag."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.params.append(_debug_option())

    def invoke(self, ctx: click.Context):
        return _guarded(ctx, lambda: super(Command, self).invoke(ctx))


class Group(click.Group):
    """A click group whose subcommands (and itself) sit behind the error boundary."""

    command_class = Command

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.params.append(_debug_option())

    def invoke(self, ctx: click.Context):
        return _guarded(ctx, lambda: super(Group, self).invoke(ctx))
