"""`njit`: numba.njit with its on-disk cache where numba can keep one, and without it where it cannot.

numba keeps compiled kernels in `$NUMBA_CACHE_DIR`, else in `__pycache__` beside the source, else in the
user's cache folder (`~/.cache/numba`). With none of them writable (a read-only install, HOME and TMPDIR
unwritable) `cache=True` raises "cannot cache function ...: no locator available" at import. Then every
kernel is compiled uncached, and one warning line says so. /tmp is not used as a fallback: numba's cache
files are pickles, and loading a pickle from a folder other users can write runs their code.
"""

from __future__ import annotations

import logging
import multiprocessing
from collections.abc import Callable
from typing import Any, TypeVar

import numba

F = TypeVar("F", bound=Callable[..., Any])

_log = logging.getLogger("btcdet")
_warned = False


def _warn_uncached() -> None:
    global _warned
    # Spawned workers import the kernels again; the parent has said it already.
    if _warned or multiprocessing.parent_process() is not None:
        return
    _warned = True
    _log.warning("warning: numba finds no writable cache folder (NUMBA_CACHE_DIR unset, the package's "
                 "__pycache__ and ~/.cache not writable): its kernels are compiled afresh in each run; set "
                 "NUMBA_CACHE_DIR to a writable folder to keep them")


def njit(**options: Any) -> Callable[[F], F]:
    """numba.njit(cache=True, **options), or numba.njit(**options) where numba has no cache locator."""
    def decorate(fn: F) -> F:
        try:
            return numba.njit(cache=True, **options)(fn)
        except RuntimeError as err:
            if "no locator available" not in str(err):
                raise
        _warn_uncached()
        return numba.njit(**options)(fn)
    return decorate
