"""What every stage shares when it writes: outputs kept apart from inputs and checked before the work, one
writer per output directory, outputs committed as a set, stale temp files of killed runs removed, and the
process pool over frames.

docs/reliability.md says what a user sees when each of these refuses or recovers.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import multiprocessing
import multiprocessing.pool
import os
import re
import shutil
import signal
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Self, TypeVar

from tqdm import tqdm

from .errors import InputError

T = TypeVar("T")
R = TypeVar("R")

LOCK_NAME = ".btcdet.lock"
# Every temp file or directory we create is named `.NAME.tmpPID`, so a later run can tell whose it was.
_TEMP_RE = re.compile(r"^\..+\.tmp(\d+)$")


def temp_path(path: Path) -> Path:
    """The hidden name `path` is written under before it is renamed into place."""
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path beside `path`; on success it replaces `path`, on any failure it is removed, so readers
    see the old file or the new one, never a partial one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        _remove(tmp)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError, NotADirectoryError):  # absent, also under a file
            path.unlink()


# ------------------------------------------------------------------------------------------------ apart
def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def check_apart(outputs: Iterable[str | Path], inputs: Iterable[str | Path]) -> None:
    """Refuse an output that is an input, lies inside an input directory or holds an input.

    Paths are compared after resolving symlinks, so a link to the data root counts as the data root.
    """
    resolved_inputs = [(Path(i), Path(i).resolve()) for i in inputs]
    for out in outputs:
        o = Path(out).resolve()
        for given, i in resolved_inputs:
            if o == i:
                raise InputError(out, f"output is an input ({given}); choose another output path")
            if _within(o, i):
                raise InputError(out, f"output lies inside the input {given}; choose another output path")
            if _within(i, o):
                raise InputError(out, f"output would hold the input {given}; choose another output path")


def _check_creatable(path: Path) -> None:
    """The nearest existing ancestor of `path` must be a directory we may write into (mkdir -p does the rest)."""
    ancestor = path.parent
    # lexists, not exists: a dangling symlink on the way is a blocker, not something mkdir can create.
    while not os.path.lexists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(path, f"cannot be created: {ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(path, f"cannot be created: no write permission in {ancestor}")


def check_writable_file(path: str | Path) -> Path:
    """InputError naming `path` unless a file can be written there (an existing file may be replaced)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "is a directory; a file path is needed")
    _check_creatable(path)
    return path


def check_writable_dir(path: str | Path) -> Path:
    """InputError naming `path` unless it is, or can be created as, a directory we may write into."""
    path = Path(path)
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise InputError(path, "no write permission in this directory")
        return path
    if os.path.lexists(path):
        raise InputError(path, "exists and is not a directory")
    _check_creatable(path)
    return path


def check_output_files(files: Iterable[str | Path | None], inputs: Iterable[str | Path] = ()) -> None:
    """Before the work: each given output file is apart from the inputs and can be written."""
    given = [Path(f) for f in files if f]
    check_apart(given, inputs)
    for f in given:
        check_writable_file(f)


# ------------------------------------------------------------------------------------------------ stage
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temps(directory: Path) -> None:
    """Remove temp files and directories in `directory` whose writing process is dead (a kill leaves them)."""
    for entry in directory.iterdir():
        match = _TEMP_RE.match(entry.name)
        if match and int(match.group(1)) != os.getpid() and not _pid_alive(int(match.group(1))):
            _remove(entry)


class _Lock:
    """An fcntl lock on OUT/.btcdet.lock holding the writer's pid; the kernel drops it when the process dies."""

    def __init__(self, directory: Path, name: str = LOCK_NAME):
        self.path = directory / name
        self.fd: int | None = None

    def acquire(self) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise InputError(self.path.parent, f"another btcdet process (pid {holder}) is writing here; wait "
                                                   "for it to finish or choose another output directory") from None
            # The previous holder unlinks the file when it releases; a lock on that old inode protects nothing.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self.fd)
        self.fd = None


class OutputStage:
    """One stage's writes into an output directory, as a context manager.

    On entry: the outputs are checked against the inputs (`check_apart`), the directory is created if needed
    and locked against a second writer, and temp files left by killed runs are removed. `file(path)` gives
    the temp path a final file is written to; on a clean exit every staged file is renamed into place, on
    an exception none is, the temps are removed and a directory this stage created is removed again if it is
    empty, so a failed run leaves the output directory as it found it.

    tag: stages with different tags lock and stage apart, so they may write one directory at the same time
    (the shards of a build-gtdb, whose files all differ by name); "" is the one lock every other stage takes.
    """

    def __init__(self, out_dir: str | Path, inputs: Iterable[str | Path] = (),
                 outputs: Iterable[str | Path] | None = None, tag: str = ""):
        self.out_dir = Path(out_dir)
        self.inputs = list(inputs)
        self.outputs = [self.out_dir] if outputs is None else list(outputs)
        self.tag = tag
        self._staged: list[tuple[Path, Path]] = []
        self._created: list[Path] = []
        self._lock = _Lock(self.out_dir, f".btcdet{tag}.lock" if tag else LOCK_NAME)
        self._discard = False

    def __enter__(self) -> Self:
        check_apart(self.outputs, self.inputs)
        try:
            # Signals held: an interrupt between creating the folder or the lock file and noting it as ours would
            # leave it behind; held, it lands here, after, and the rollback removes both.
            with _signals_held():
                self._makedirs(self.out_dir)
                self._lock.acquire()
            remove_stale_temps(self.out_dir)
        except BaseException:
            self._rollback()
            raise
        return self

    @property
    def stage_dir(self) -> Path:
        return self.out_dir / f".btcdet-stage{self.tag}.tmp{os.getpid()}"

    def file(self, final: str | Path) -> Path:
        """Register `final` (inside the output directory) and return the temp path to write it to."""
        final = Path(final)
        rel = final.resolve().relative_to(self.out_dir.resolve())
        tmp = self.stage_dir / rel
        tmp.parent.mkdir(parents=True, exist_ok=True)
        self._staged.append((tmp, final))
        return tmp

    def discard(self) -> None:
        """Leave without committing (a run stopped on purpose before its end)."""
        self._discard = True

    def _makedirs(self, directory: Path) -> None:
        missing = []
        d = directory
        while not d.exists():
            missing.append(d)
            d = d.parent
        if d.exists() and not d.is_dir():
            raise InputError(directory, f"cannot create the output directory: {d} is a file")
        for m in reversed(missing):
            try:
                m.mkdir()
            except FileExistsError:  # made meanwhile by a stage of another tag: not ours to remove
                continue
            self._created.append(m)

    def _commit(self) -> None:
        for tmp, final in self._staged:
            self._makedirs(final.parent)
            os.replace(tmp, final)

    def _rollback(self) -> None:
        _remove(self.stage_dir)
        self._lock.release()
        for d in reversed(self._created):
            with contextlib.suppress(OSError):
                d.rmdir()  # only when empty: anything else in it is not ours to remove

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None and not self._discard:
            try:
                self._commit()
            except BaseException:
                self._rollback()
                raise
            _remove(self.stage_dir)
            self._lock.release()
        else:
            self._rollback()


# ------------------------------------------------------------------------------------------------ pool
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux), and exit now if it already has.

    A parent killed with -9 runs no cleanup, so its pool's workers would otherwise live on, finish their task
    and (in assemble-shapes) commit work beside a rerun's."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def worker_init(parent: int) -> None:
    """Initializer of every pool worker (spawned or forked).

    - It never takes SIGINT (see process_pool), and SIGTERM (the pool's terminate) ends it at once: a forked
      worker would otherwise run the parent's handlers, which turn both into exceptions.
    - It dies with its parent (_die_with_parent).
    - numba at one thread: the pool already runs one process per core, numba's threads would oversubscribe.
    """
    import numba

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    _die_with_parent(parent)
    numba.set_num_threads(1)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM held back over a short critical section (creating an output's folder and lock, starting
    a pool): blocked in this thread, so that processes it starts inherit the mask, and, should one reach another
    thread of the process, only noted; the command's own handlers get what came meanwhile at the end."""
    held = (signal.SIGINT, signal.SIGTERM)
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        yield
        return
    came: list[int] = []
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    handlers = {s: signal.signal(s, lambda signum, frame: came.append(signum)) for s in held}
    try:
        yield
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        for signum in dict.fromkeys(came):
            signal.raise_signal(signum)


@contextlib.contextmanager
def process_pool(workers: int, method: str = "spawn") -> Iterator[multiprocessing.pool.Pool]:
    """The one process pool of every stage: `workers` processes started by `method`, each set up by
    worker_init, terminated on leaving (on an error or an interrupt too, so none is left running).

    The workers never take SIGINT: Ctrl-C reaches the whole process group, and only the parent is to answer it
    (with one line, cli/errors.py), terminating its workers; a worker that took it would print a traceback.
    While the pool starts, SIGINT and SIGTERM are held back (_signals_held): an interrupt must not cut the
    parent off in the middle of starting a worker, which would then die reading half its start-up data, with a
    traceback. The workers start with both blocked (a spawned one keeps the mask across its exec) until
    worker_init."""
    with _signals_held():
        pool = multiprocessing.get_context(method).Pool(workers, initializer=worker_init, initargs=(os.getpid(),))
    try:
        yield pool
    finally:
        pool.terminate()
        pool.join()


def map_frames(fn: Callable[[T], R], tasks: Sequence[T], workers: int = 1, desc: str = "", progress: bool = False,
               chunksize: int | None = None) -> Iterator[R]:
    """Yield fn(task) in task order, in `workers` spawned processes (numba at one thread each) or in this one.

    Spawn, not fork: the parent may hold torch or numba threads that a fork would copy mid-state. An
    InputError raised in a worker reaches the caller as itself (it pickles by its parts).
    """
    with tqdm(total=len(tasks), desc=desc, unit="frame", disable=not progress) as bar:
        if workers > 1 and len(tasks) > 1:
            size = max(1, min(16, len(tasks) // (4 * workers))) if chunksize is None else chunksize
            with process_pool(min(workers, len(tasks))) as pool:
                for result in pool.imap(fn, tasks, chunksize=size):
                    bar.update()
                    yield result
        else:
            for task in tasks:
                result = fn(task)
                bar.update()
                yield result

