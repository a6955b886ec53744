"""The one error boundary of every command: bad input and OS failures become `error: PATH[:LINE]: reason` on
stderr and exit status 1, with no traceback; SIGINT (Ctrl-C) and SIGTERM (a scheduler's kill) become the line
`interrupted` and exit status 130 and 143, after every cleanup on the way out has run (temp files, stage
folders, the output lock, pool workers). `--debug` (or BTCDET_DEBUG=1) lets errors through as tracebacks."""

from __future__ import annotations

import errno
import os
import signal
import sys
import threading
from typing import Self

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


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGINT, raised in the main thread wherever the command is, so that every cleanup on the way
    out runs. A KeyboardInterrupt, so that code that already stops cleanly on Ctrl-C (DataLoader workers, a
    process pool) does on SIGTERM too."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class _Signals:
    """SIGTERM and SIGINT raise Interrupted while the block runs; the handlers before it come back after it."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.received: int | None = None
        self._before: dict = {}

    def _handle(self, signum: int, frame) -> None:
        if self.received is not None:
            return  # a second signal must not cut short the cleanup the first one started
        self.received = signum
        raise Interrupted(signum)

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():  # only the main thread may set handlers
            self._before = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._before.items():
            signal.signal(s, handler)


def _guarded(ctx: click.Context, call):
    with _Signals() as signals:
        try:
            return call()
        except BaseException as err:
            # After a signal, whatever ends the command (also the error of a worker that the same signal stopped)
            # is the interruption.
            if signals.received is not None or isinstance(err, KeyboardInterrupt):
                click.echo("interrupted", err=True)
                sys.exit(128 + (signals.received or signal.SIGINT))
            if not isinstance(err, (InputError, OSError)) or ctx.meta.get(_META_KEY) \
                    or os.environ.get(DEBUG_ENV, "") not in ("", "0"):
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
