"""Writing files atomically: a temporary name in the same folder, then a rename, so an
interrupted run never leaves a half-written file under the final name.

Every write, folder creation and removal of the tool goes through here, and while a run
owns its output folder (`output_folder.OutputFolder.owning`) each one is first
checked by that folder's guard (inside --out, no symlink, never an input)."""

import contextlib
import contextvars
import io
import json
import os
import secrets
import stat
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from rvggt_jax.errors import UserError

# (path, action) -> path, raising where the action is not allowed; None: no run owns a folder.
_guard: contextvars.ContextVar[Callable[[Path, str], Path] | None] = contextvars.ContextVar("guard", default=None)


@contextlib.contextmanager
def guarded_by(check: Callable[[Path, str], Path]) -> Iterator[None]:
    """Every write, mkdir and removal below is checked by `check` for the block."""
    token = _guard.set(check)
    try:
        yield
    finally:
        _guard.reset(token)


@contextlib.contextmanager
def unguarded() -> Iterator[None]:
    """For the block, writes of the tool's own caches (not a run's outputs): no guard."""
    token = _guard.set(None)
    try:
        yield
    finally:
        _guard.reset(token)


# Called with each file's path just before it is renamed into place (`recording_commits`).
_on_commit: contextvars.ContextVar[Callable[[Path], None] | None] = contextvars.ContextVar("commits", default=None)


@contextlib.contextmanager
def recording_commits(record: Callable[[Path], None]) -> Iterator[None]:
    """For the block, `record(path)` is called before every file is renamed to `path`:
    first, so that no interrupt between the rename and the record can leave a file the
    record lacks (a record of a file not yet there is found missing and left out)."""
    token = _on_commit.set(record)
    try:
        yield
    finally:
        _on_commit.reset(token)


def checked(path: str | Path, action: str = "write") -> Path:
    """`path`, once the active guard (if any) allows `action` on it, and, for a write,
    once it can be written (`check_target`)."""
    guard = _guard.get()
    path = guard(Path(path), action) if guard is not None else Path(path)
    if action == "write":
        check_target(path)
    return path


# A temporary is ".NAME.XXXXXXXX.part" beside NAME (8 random hex digits): 15 bytes more than
# NAME, whose front is cut where NAME is near the folder's NAME_MAX.
TEMPORARY_SUFFIX = ".part"
_TEMPORARY_EXTRA = 1 + 1 + 8 + len(TEMPORARY_SUFFIX)


def name_max(folder: str | Path) -> int:
    """The longest file name (bytes) the filesystem of `folder` (or its nearest existing
    parent) takes."""
    folder = Path(os.path.abspath(folder))
    while not folder.is_dir() and folder != folder.parent:
        folder = folder.parent
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def check_target(path: str | Path) -> None:
    """A file can be written to `path` atomically, or UserError (one line): its name fits
    the folder's NAME_MAX, an existing file there is a regular file or a symbolic link
    (the rename replaces either; a folder, device, FIFO or socket is never replaced), and
    an existing folder holding it is one this process may write in."""
    path = Path(path)
    if len(os.fsencode(path.name)) > name_max(path.parent):
        raise UserError(f"cannot write {path}: its name is longer than the {name_max(path.parent)} bytes allowed")
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        pass
    except OSError as e:
        raise UserError(f"cannot write {path}: {e.strerror or e}") from None
    else:
        if stat.S_ISLNK(info.st_mode):  # the rename replaces the link: it must stand for a file
            try:
                info = os.stat(path)
            except OSError:
                pass  # a dangling link: a file to be
        if stat.S_ISDIR(info.st_mode):
            raise UserError(f"refusing to write {path}: it is a folder; give a file name")
        if not (stat.S_ISREG(info.st_mode) or stat.S_ISLNK(info.st_mode)):
            from rvggt_jax.reading import kind_of

            raise UserError(f"refusing to write {path}: it is {kind_of(info.st_mode)}, not a regular file")
    folder = path.parent
    if folder.is_dir() and not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"cannot write {path}: folder {folder} is not writable")


def make_dirs(path: str | Path) -> Path:
    """mkdir -p through the guard."""
    path = checked(path, "mkdir")
    path.mkdir(parents=True, exist_ok=True)
    return path


def remove(path: str | Path) -> None:
    """Removes a file (or an empty folder) through the guard."""
    path = checked(path, "remove")
    if path.is_dir() and not path.is_symlink():
        path.rmdir()
    else:
        path.unlink(missing_ok=True)


def _new_temporary(path: Path, mode: int = 0o666) -> tuple[int, Path]:
    """(fd, name) of a new file beside `path` under a random name: O_EXCL, so an existing
    file or a symbolic link planted under that name is never opened or written through."""
    name = os.fsencode(path.name)[: max(1, name_max(path.parent) - _TEMPORARY_EXTRA)]  # a long name's fits too
    while True:
        tmp = path.parent / f".{os.fsdecode(name)}.{secrets.token_hex(4)}{TEMPORARY_SUFFIX}"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode), tmp
        except FileExistsError:
            continue


def _commit(tmp: Path, path: Path) -> None:
    """Renames the finished `tmp` to `path` (a link there is replaced, never followed); if
    that fails, `tmp` is removed and the error names `path`, not the temporary name."""
    record = _on_commit.get()
    try:
        if record is not None:
            record(path)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise type(e)(e.errno, f"cannot write {path}: {e.strerror or e}") from None
    except BaseException:  # a signal's KeyboardInterrupt before the rename: no temporary left
        tmp.unlink(missing_ok=True)
        raise


def new_temporary(path: str | Path) -> Path:
    """For a writer that opens files by name (the Rerun SDK): an empty new file beside the
    guarded `path`, to be finished with `commit` (or removed)."""
    fd, tmp = _new_temporary(checked(path))
    os.close(fd)
    return tmp


def commit(tmp: Path, path: str | Path) -> None:
    """`tmp` (from `new_temporary`) becomes the guarded `path`."""
    _commit(tmp, checked(path))


def atomic_write(path: str | Path, data: bytes | str, mode: int = 0o666) -> None:
    """Writes `data` to `path` atomically, with the usual file mode (`mode`, default 0666,
    less the process umask, which is applied by the kernel and never changed here)."""
    path = checked(path)
    fd, tmp = _new_temporary(path, mode)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
    except OSError as e:  # a full disk: the error names the file, not its temporary
        tmp.unlink(missing_ok=True)
        raise type(e)(e.errno, e.strerror or str(e), str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _commit(tmp, path)


def write_json(path: str | Path, obj: Any) -> None:
    """Strict JSON (NaN and infinities are written as null, never as bare NaN/Infinity)."""
    atomic_write(path, json.dumps(_finite(obj), indent=1, allow_nan=False))


def _finite(obj):
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def npy_bytes(array: np.ndarray) -> bytes:
    bio = io.BytesIO()
    np.save(bio, array)
    return bio.getvalue()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    bio = io.BytesIO()
    np.savez(bio, **arrays)
    return bio.getvalue()


class atomic_open:
    """`with atomic_open(path) as f:` writes a binary file under a temporary name that
    becomes `path` only when the block finishes without an exception (for outputs too
    large to build in memory first)."""

    def __init__(self, path: str | Path):
        self.path = checked(path)

    def __enter__(self):
        fd, self.tmp = _new_temporary(self.path)
        self.file = os.fdopen(fd, "wb")
        return self.file

    def __exit__(self, exc_type, exc, tb):
        try:
            self.file.close()  # its last write can fail here (a full disk)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            if exc_type is None:
                raise
            return False  # the block's own error is the one to report
        if exc_type is not None:
            self.tmp.unlink(missing_ok=True)
        else:
            _commit(self.tmp, self.path)
        return False
