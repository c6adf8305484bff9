"""Atomic file writes: a reader never sees a half-written file or a half-written directory.

Output paths are never invented: a command that writes a directory (``-o DIR``) creates DIR
itself, never its parents; anything deeper missing is an :class:`InputError`, not a silent
``mkdir -p``. :func:`directory_atomic` builds a directory as one unit.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from calib.errors import InputError


def is_device(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an existing output that is not a file or folder (``/dev/null``,
    ``/dev/stdout``, a FIFO): written in place, never replaced by a renamed file."""
    p = Path(path)
    return p.exists() and not p.is_file() and not p.is_dir()


@contextlib.contextmanager
def refused_by_the_disk(path: str | os.PathLike, option: str | None = None):
    """An OSError creating an output (a full disk, a quota, a folder that refuses new entries
    though it looks writable) as bad input naming the output, not a traceback."""
    try:
        yield
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror or exc} (nothing written)",
                         source=str(path), field=option) from None


def check_writable_parent(path: str | os.PathLike, option: str = "-o") -> None:
    """Refuse an output whose folder does not exist or cannot be written (a device such as
    ``/dev/null``: the device itself must be writable). The folder is tried with an empty
    temporary file, so a folder that only looks writable (root on /sys, a read-only share)
    is refused before any work, not after it."""
    if is_device(path):
        if not os.access(path, os.W_OK):
            raise InputError("cannot write to this device", source=str(path), field=option)
        return
    parent = Path(path).parent
    if parent.exists() and not parent.is_dir():
        raise InputError(f"{str(parent)!r} is not a directory", source=str(path), field=option)
    if not parent.is_dir():
        raise InputError(f"directory {str(parent)!r} does not exist (create it first)",
                         source=str(path), field=option)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"directory {str(parent)!r} is not writable", source=str(path),
                         field=option)
    with refused_by_the_disk(path, option):     # a file made and removed: os.access reads
        fd, probe = tempfile.mkstemp(prefix=f".{Path(path).name}.{os.getpid()}.",
                                     suffix=".tmp", dir=parent)   # only the mode bits (root)
        os.close(fd)
        os.unlink(probe)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    write_texts_atomic({path: text})


def write_texts_atomic(texts: dict) -> None:
    """Write several files as one unit (``{path: text}``): every text goes to a temporary file
    in its target's folder first, and only when all are written are they renamed into place,
    one after the other with SIGINT/SIGTERM held back. A failure before the renames (a full
    disk, an exception, Ctrl-C) removes the temporaries and leaves every target as it was."""
    targets = {_target(path): text for path, text in texts.items()}
    temps: dict[Path, str] = {}
    try:
        for path, text in targets.items():
            if not is_device(path):
                temps[path] = _write_temporary(path, text)
    except BaseException:
        for tmp in temps.values():
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise
    with _signals_held():
        for path, text in targets.items():
            if path in temps:
                os.replace(temps[path], path)
            else:
                _write_device(path, text)


def _target(path: str | os.PathLike) -> Path:
    """The file to write for ``path`` (a symlink's target; a command's own -o DIR created)."""
    path = Path(path)
    if is_device(path):
        return path
    if path.is_symlink():                    # the file it points to, not the link replaced
        path = Path(os.path.realpath(path))
    if not path.parent.exists() and path.parent.parent.is_dir():
        with refused_by_the_disk(path.parent):
            path.parent.mkdir(exist_ok=True)     # a command's own -o DIR, never its parents
    check_writable_parent(path)
    if path.is_dir():
        raise InputError("is a directory, expected a file name", source=str(path), field="-o")
    return path


def _write_temporary(path: Path, text: str) -> str:
    """``text`` in a new temporary file next to ``path``, flushed to disk; its name."""
    _remove_orphans(path.parent, f".{path.name}.", ".tmp")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                                   dir=path.parent)
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror or exc}", source=str(path)) from None
    try:
        os.chmod(tmp, 0o666 & ~_umask())     # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError):            # the disk full: nothing written, exit 2
            raise InputError(f"cannot write: {exc.strerror or exc} (nothing written)",
                             source=str(path)) from None
        raise
    return tmp


@contextlib.contextmanager
def _signals_held():
    """SIGINT and SIGTERM delivered after the block (main thread; elsewhere a no-op)."""
    import signal
    import threading
    held = {signal.SIGINT, signal.SIGTERM}
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def _write_device(path: Path, text: str) -> None:
    """``text`` into a device or FIFO as it is (renaming a file onto ``/dev/null`` as root
    replaced the device with a regular file)."""
    try:
        with open(path, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror or exc}", source=str(path)) from None


def write_json_atomic(path: str | os.PathLike, obj, indent: int = 2, compact_keys=()) -> None:
    """JSON with ``indent``; lists under a key of ``compact_keys`` one compact item per line."""
    write_text_atomic(path, dumps_json(obj, indent, compact_keys) + "\n")


def dumps_json(obj, indent: int = 2, compact_keys=()) -> str:
    """``json.dumps`` (no NaN) where long per-item lists stay legible and fast to write: the
    lists found under ``compact_keys`` (any depth) are written with one item per line, each
    item by the C encoder without spaces (10,000 residual records: 0.03 s instead of 0.2 s)."""
    lists: list[list] = []

    def swap(node):
        if isinstance(node, dict):
            out = {}
            for k, v in node.items():
                if k in compact_keys and isinstance(v, list) and v:
                    lists.append(v)
                    out[k] = f"\0compact{len(lists) - 1}\0"
                else:
                    out[k] = swap(v)
            return out
        if isinstance(node, list):
            return [swap(v) for v in node]
        return node

    text = json.dumps(swap(obj) if compact_keys else obj, indent=indent, allow_nan=False)
    for i, items in enumerate(lists):
        marker = json.dumps(f"\0compact{i}\0")
        lead = _leading_spaces(text, marker)
        pad = " " * (lead + (indent or 0))
        body = f",\n{pad}".join(json.dumps(v, separators=(",", ":"), allow_nan=False) for v in items)
        text = text.replace(marker, f"[\n{pad}{body}\n{' ' * lead}]", 1)
    return text


def _leading_spaces(text: str, marker: str) -> int:
    """Indentation (spaces) of the line holding ``marker``."""
    line = text[text.rfind("\n", 0, text.index(marker)) + 1:]
    return len(line) - len(line.lstrip(" "))


@contextlib.contextmanager
def directory_atomic(path: str | os.PathLike, own_files=()):
    """Build a directory as one unit: yields a temporary folder next to ``path``; when the
    block ends without error it becomes ``path``; on error it is removed.

    ``path`` may be missing (it is created; its parent must exist), empty, or hold only
    ``own_files`` (a previous run's: replaced as a whole, never mixed with the new run).
    Anything else in it is refused, so nothing of the user's is overwritten.
    """
    shown, path = str(path), Path(path).resolve()
    check_writable_parent(path)
    if Path.cwd().resolve().is_relative_to(path):
        raise InputError("is the current directory (or holds it): choose a new directory, e.g. "
                         "-o cell", source=shown, field="-o")
    if path.exists():
        if not path.is_dir():
            raise InputError("exists and is not a directory", source=str(path), field="-o")
        foreign = sorted(p.name for p in path.iterdir() if p.name not in set(own_files))
        if foreign:
            raise InputError(f"exists and holds other files ({', '.join(foreign[:3])}): choose a "
                             "new or empty directory", source=str(path), field="-o")
    _remove_orphans(path.parent, f".{path.name}.", ".tmp")
    with refused_by_the_disk(shown, "-o"):
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                                    dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        _swap_in(tmp, path, shown)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _swap_in(tmp: Path, path: Path, shown: str) -> None:
    """Rename ``tmp`` to ``path``; a previous ``path`` is moved aside whole, then removed."""
    if not path.exists():
        os.replace(tmp, path)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".old",
                                dir=path.parent))
    try:
        os.replace(path, old / "previous")         # the old run, whole, out of the way
    except OSError as exc:
        shutil.rmtree(old, ignore_errors=True)
        raise InputError(f"cannot replace the directory: {exc.strerror or exc}", source=shown,
                         field="-o") from None
    try:
        os.replace(tmp, path)
    except OSError:
        os.replace(old / "previous", path)         # put the old run back
        raise
    finally:
        shutil.rmtree(old, ignore_errors=True)


def _remove_orphans(folder: Path, prefix: str, suffix: str) -> None:
    """Remove temporary files/folders a killed writer left behind: their name carries the
    writer's process id, and that process no longer exists."""
    try:
        names = [p for p in folder.iterdir() if p.name.startswith(prefix)
                 and p.name.endswith((suffix, ".old"))]
    except OSError:
        return
    for p in names:
        pid = p.name[len(prefix):].split(".", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or _alive(int(pid)):
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                p.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:             # exists, owned by someone else
        return True
    return True


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
