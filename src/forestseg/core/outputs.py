"""Output safety: an output never names an input, a command's outputs appear all together or not at all, and
the temporaries of a run that died are cleaned up by the next one.

- :func:`check_outputs` compares every output with every input by file identity (device + inode, so
  symlinks, hard links, ``./`` spellings and case on case-insensitive file systems all count as the same
  file) before any work starts.
- :func:`atomic_path` is the one atomic-write helper: a temporary in the output's own folder (same file
  system, so the rename cannot fail with EXDEV), renamed at the end. Inside a :func:`transaction` the rename
  of the outputs it covers waits until the whole command has succeeded; on any error (SIGINT and SIGTERM
  included, see :func:`signals_as_interrupts`) every temporary is removed.
- Temporaries carry the writer's process id (``.NAME.PID-TOKEN.tmp.EXT``): :func:`clean_stale` removes
  those whose process is gone (a run killed with -9).
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import secrets
import shutil
import _thread
import signal
import sys
import threading
from pathlib import Path

from .errors import InvalidParameterError

log = logging.getLogger(__name__)

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-[0-9a-f]{8}\.tmp(\.[^.]*)?$")


class Terminated(KeyboardInterrupt):
    """SIGTERM (timeout, SLURM, docker stop), raised like Ctrl-C so that every cleanup path runs."""


# ----------------------------------------------------------------------------------------------- identity
def _case_insensitive(folder: Path) -> bool:
    """Whether `folder`'s file system ignores case (probed with the folder's own name)."""
    name = folder.name
    if not name or name.swapcase() == name:
        return False
    try:
        return os.path.samestat(os.stat(folder), os.stat(folder.parent / name.swapcase()))
    except OSError:
        return False


def identity(path) -> tuple:
    """A key equal for two spellings of one file: (device, inode) when it exists, else its folder's identity
    and its name (case-folded on case-insensitive file systems)."""
    path = Path(os.path.abspath(os.fspath(path)))
    with contextlib.suppress(OSError):
        st = os.stat(path)
        return ("file", st.st_dev, st.st_ino)
    parent = path.parent
    with contextlib.suppress(OSError):
        st = os.stat(parent)
        name = path.name.casefold() if _case_insensitive(parent) else path.name
        return ("new", st.st_dev, st.st_ino, name)
    return ("path", os.path.realpath(path))


def check_outputs(outputs, inputs, *, dirs=()) -> None:
    """Refuse, before any work, outputs that name an input or each other, and unwritable output folders.

    Parameters
    ----------
    outputs : paths of the files the command will write
    inputs : paths of every file it reads (clouds, configuration, reference)
    dirs : output folders; an input inside one of them is refused too (the folder's contents get replaced)
    """
    outputs = [Path(p) for p in outputs if p is not None]
    inputs = [Path(p) for p in inputs if p is not None]
    of_input = {}
    for path in inputs:
        of_input.setdefault(identity(path), path)
    seen = {}
    for out in outputs:
        if out.is_dir():
            raise InvalidParameterError(f"{out}: is a folder, a file is needed here")
        key = identity(out)
        if key in of_input:
            raise InvalidParameterError(f"{out}: is the input {of_input[key]}; an output never replaces an input")
        if key in seen:
            raise InvalidParameterError(f"{out}: names the same file as the output {seen[key]}")
        seen[key] = out
    for folder in dirs:
        folder = Path(os.path.realpath(folder))
        for path in inputs:
            real = Path(os.path.realpath(path))
            if folder == real or folder in real.parents:
                raise InvalidParameterError(f"{path}: the input lies in the output folder {folder}, whose "
                                            "contents are replaced; choose another output folder")
    for folder in {out.parent for out in outputs} | {Path(d).parent for d in dirs}:
        check_writable(folder)
        clean_stale(folder)


def check_writable(folder) -> None:
    """The nearest existing folder of `folder` must be a writable folder."""
    folder = Path(os.path.abspath(os.fspath(folder)))
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise InvalidParameterError(f"{existing}: is not a folder, outputs cannot go under it")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InvalidParameterError(f"{existing}: folder is not writable")


# ----------------------------------------------------------------------------------------------- temporaries
def temp_name(path) -> Path:
    """``.NAME.PID-TOKEN.tmp.EXT`` beside `path` (the extension kept: writers choose the format by it)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    try:  # a killed process nobody has reaped yet (a zombie) still answers signal 0 but writes nothing more
        with open(f"/proc/{pid}/stat", "rb") as handle:
            return handle.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):  # no /proc (macOS, Windows): trust the signal
        return True


def clean_stale(folder) -> list[Path]:
    """Remove the temporaries in `folder` whose writing process no longer exists; returns them."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        match = _TEMP.match(entry.name)
        if not match or int(match["pid"]) == os.getpid() or _alive(int(match["pid"])):
            continue
        path = Path(entry.path)
        target = path.with_name(match["name"])
        if entry.name.endswith(".tmp" + _KEPT) and not os.path.lexists(target):
            # a run killed while renaming its outputs: the old version goes back in place
            with contextlib.suppress(OSError):
                os.rename(path, target)
                log.warning("%s: restored from a run that died while replacing it (pid %s)", target,
                            match["pid"])
                continue
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(path)
            else:
                path.unlink()
        except OSError as error:
            log.warning("%s: stale temporary of a dead run (pid %s) could not be removed: %s", path,
                        match["pid"], error)
            continue
        log.warning("%s: removed the stale temporary of a dead run (pid %s)", path, match["pid"])
        removed.append(path)
    return removed


def _unlink(path) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)


def _new_temp(path: Path) -> Path:
    tmp = temp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies, as for any file
    os.close(fd)
    return tmp


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside `path`; it becomes `path` only if the block succeeds (inside a
    :func:`transaction` covering `path`: when the whole transaction does)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_temp(path)
    try:
        yield tmp
    except BaseException:
        _unlink(tmp)
        raise
    tx = getattr(_local, "transaction", None)
    if tx is not None and tx.covers(path):
        tx.stage(path, tmp)
        return
    try:
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise


# ----------------------------------------------------------------------------------------------- transactions
_local = threading.local()
_KEPT = ".kept"  # the extension of an output's old version held while a transaction renames (see clean_stale)


def _keep_old(path: Path) -> Path | None:
    """The old version of `path` under a temporary name (a hard link, or the file moved aside where links
    are not possible), or None when there is none; an output that cannot be linked nor moved (immutable)
    raises here, before any output is replaced."""
    if not os.path.lexists(path):
        return None
    old = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{_KEPT}")
    try:
        os.link(path, old, follow_symlinks=False)
    except OSError:  # no hard links on this file system: move it aside (an immutable file raises here)
        try:
            os.rename(path, old)
        except OSError as error:  # named by the output, not by the temporary
            raise OSError(error.errno, f"{error.strerror} (the output cannot be replaced)", str(path)) from None
    return old


class _Transaction:
    def __init__(self, files, dirs):
        self.files = {os.path.realpath(p) for p in files}
        self.dirs = [os.path.realpath(d) for d in dirs]
        self.pending: dict[str, tuple[Path, Path]] = {}

    def covers(self, path) -> bool:
        real = os.path.realpath(path)
        return real in self.files or any(real.startswith(d + os.sep) for d in self.dirs)

    def stage(self, path: Path, tmp: Path) -> None:
        key = os.path.realpath(path)
        if key in self.pending:  # written twice: the later version wins
            _unlink(self.pending[key][1])
        self.pending[key] = (path, tmp)

    def staged(self, path) -> Path:
        item = self.pending.get(os.path.realpath(path))
        return item[1] if item else Path(path)

    def commit(self) -> None:
        """Rename every staged temporary into place, or none: each existing output is first kept as a hard
        link (else moved aside), so that a rename failing part-way (an immutable file, a full or lost file
        system) puts the old files back; the kept versions are removed once every new one is in place."""
        items = list(self.pending.values())
        kept: list[tuple[Path, Path | None]] = []  # (output, its old version or None), in rename order
        done = 0
        try:
            for path, _ in items:
                kept.append((path, _keep_old(path)))
            for path, tmp in items:
                os.replace(tmp, path)
                done += 1
        except BaseException:
            for index, (path, old) in enumerate(kept):
                with contextlib.suppress(OSError):
                    if old is not None:
                        os.replace(old, path)
                    elif index < done:  # a new output that had no old version
                        os.unlink(path)
                if old is not None:  # a hard link to a file that never left its place stays behind
                    _unlink(old)
            for _, tmp in items[done:]:
                _unlink(tmp)
            raise
        else:
            for _, old in kept:
                if old is not None:
                    _unlink(old)
        finally:
            self.pending.clear()

    def abort(self) -> None:
        for _, tmp in self.pending.values():
            _unlink(tmp)
        self.pending.clear()


@contextlib.contextmanager
def transaction(files=(), dirs=()):
    """Writes through :func:`atomic_path` to `files` (or anything under `dirs`) are renamed into place
    together when the block succeeds, and all removed when it fails."""
    outer = getattr(_local, "transaction", None)
    tx = _Transaction(files, dirs)
    _local.transaction = tx
    try:
        yield tx
    except BaseException:
        tx.abort()
        raise
    else:
        tx.commit()
    finally:
        _local.transaction = outer


def staged(path) -> Path:
    """Where the current transaction holds the pending version of `path` (else `path`), to read it back."""
    tx = getattr(_local, "transaction", None)
    return tx.staged(path) if tx is not None else Path(path)


# ----------------------------------------------------------------------------------------------- folders
def temp_dir(target) -> Path:
    """A new temporary folder beside the folder `target`, named as :func:`temp_name` (cleaned when stale)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    path = Path(os.path.abspath(target.parent / f".{target.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp"))
    path.mkdir()
    return path


def replace_dir(new: Path, target: Path, keep=()) -> None:
    """Make the finished folder `new` the folder `target`: two renames (target aside, new in place), so the
    old and new contents are never mixed. Entries named in `keep` move from the old folder to the new."""
    new, target = Path(new), Path(target)
    if not target.exists():
        os.rename(new, target)
        return
    old = temp_dir(target)
    old.rmdir()
    os.rename(target, old)
    try:
        for name in keep:
            if (old / name).exists() and not (new / name).exists():
                os.rename(old / name, new / name)
        os.rename(new, target)
    except BaseException:
        for name in keep:  # put the old folder back as it was
            if (new / name).exists() and not (old / name).exists():
                with contextlib.suppress(OSError):
                    os.rename(new / name, old / name)
        with contextlib.suppress(OSError):
            os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------------- signals
_RECEIVED: list[int] = []  # the SIGINT / SIGTERM that arrived in the current signals_as_interrupts block


def received_signal() -> int | None:
    """The SIGINT or SIGTERM received during the current :func:`signals_as_interrupts` block, if any: a
    compiled library that called back into Python when it arrived (lazrs writing a file) turns the
    interrupt into its own error, and the command must still exit 130 / 143."""
    return _RECEIVED[-1] if _RECEIVED else None


@contextlib.contextmanager
def signals_as_interrupts():
    """SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) in the main thread for the block, so that it
    cleans up exactly like Ctrl-C; both are recorded (:func:`received_signal`). An interrupt that lands while
    Python runs a finaliser (a Dask future's ``__del__``) would be printed and dropped: it is raised again."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        _RECEIVED.append(signum)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)

    def unraisable(hook_args):
        if isinstance(hook_args.exc_value, KeyboardInterrupt) and _RECEIVED:
            # from another thread, so that it lands once the finaliser has returned
            threading.Timer(0.05, _thread.interrupt_main, (_RECEIVED[-1],)).start()
        else:
            default_hook(hook_args)

    _RECEIVED.clear()
    previous = signal.signal(signal.SIGTERM, handler)
    previous_int = signal.signal(signal.SIGINT, handler) if signal.getsignal(signal.SIGINT) is \
        signal.default_int_handler else None
    default_hook, sys.unraisablehook = sys.unraisablehook, unraisable
    try:
        yield
    finally:
        sys.unraisablehook = default_hook
        signal.signal(signal.SIGTERM, previous)
        if previous_int is not None:
            signal.signal(signal.SIGINT, previous_int)
