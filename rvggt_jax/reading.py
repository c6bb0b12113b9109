"""The one way the tool reads a file, whether a flag names it or it is implied (the
images.txt beside a cameras.txt, a previous run.json, the viewer's cameras.json and
images, the config, a saved map).

Every read:
- refuses what is not a regular file without blocking on it: the file is opened with
  O_NONBLOCK (a FIFO with no writer, a terminal or a device never holds the open), then
  checked with fstat on the open descriptor (so what is checked is what is read);
- records the file's identity (device, inode) as an input of this process (`is_input`),
  so no later write of the run replaces it (`output_folder.OutputFolder.check`);
- is bounded: in bytes, and for JSON in nesting depth, so a damaged or hostile file is one
  error line, never a stalled process, a memory blow-up or a RecursionError traceback.

A file another library opens by name (a video for OpenCV, the weights' memory map) is
checked first with `check_regular`, which does the same short of reading it.

Damaged records (`RecordError`): each file kind's reader validates what it takes against
its own schema with the small checkers below (`integer`, `number`, `matrix`, ...), which
name the field that fails; the caller turns that into one warning or one error line.
"""

import errno
import json
import math
import numbers
import os
import re
import stat
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from rvggt_jax.errors import UserError

MAX_JSON_BYTES = 2 * 2**30  # cameras.json takes about 1.4 KB a frame: some 1.5 million frames
MAX_JSON_DEPTH = 64  # our records nest 5 deep; CPython's parser recurses per level

_KINDS = {
    stat.S_IFDIR: "a folder",
    stat.S_IFIFO: "a FIFO (named pipe)",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFSOCK: "a socket",
}

_read: set[tuple[int, int]] = set()  # (st_dev, st_ino) of every file read by this process


def is_input(identity: tuple[int, int] | None) -> bool:
    """Whether the file of this (st_dev, st_ino) was read as an input (no copy of the set)."""
    return identity in _read


def forget_inputs() -> None:
    """A new command starts with no inputs read (`cli.main`: one process may run many)."""
    _read.clear()


def kind_of(mode: int) -> str:
    """What a file of st_mode `mode` is, in words ("a FIFO (named pipe)", ...)."""
    return _KINDS.get(stat.S_IFMT(mode), "not a regular file")


def _kind_at(path: str | Path) -> str | None:
    try:
        return kind_of(os.stat(path).st_mode)
    except OSError:
        return None


def _open_regular(path: str | Path, what: str, as_input: bool) -> int:
    """An fd open for reading on `path`, a regular file (else UserError, one line)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise UserError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise UserError(f"{what} {path} is a folder, not a file") from None
    except OSError as e:
        kind = _kind_at(path) if e.errno == errno.ENXIO else None  # a socket cannot be opened: say what it is
        if kind is not None:
            raise UserError(f"{what} {path} is {kind}, not a regular file") from None
        raise UserError(f"cannot read {what} {path}: {e.strerror or e}") from None
    except ValueError:  # a NUL in the path
        raise UserError(f"{what} {path!r} is not a usable path") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        raise UserError(f"{what} {path} is {kind_of(info.st_mode)}, not a regular file")
    os.set_blocking(fd, True)  # a regular file: reads never block on a writer
    if as_input:
        _read.add((info.st_dev, info.st_ino))
    return fd


def open_file(path: str | Path, what: str = "the file", as_input: bool = True) -> BinaryIO:
    """A binary file object open for reading on the regular file `path` (for readers that
    take one: np.load, zipfile), recorded as an input."""
    return os.fdopen(_open_regular(path, what, as_input), "rb")


def check_regular(path: str | Path, what: str = "the file", as_input: bool = True) -> Path:
    """`path`, once it is known to be a regular file (opened without blocking, fstat'd)
    and recorded as an input: for files another library opens by name."""
    os.close(_open_regular(path, what, as_input))
    return Path(path)


def read_bytes(path: str | Path, what: str = "the file", max_bytes: int | None = None, as_input: bool = True) -> bytes:
    """The whole of a regular file; more than `max_bytes` is refused in one line.
    `as_input=False` for the tool's own records in its output folder (a previous run.json),
    which the run replaces."""
    fd = _open_regular(path, what, as_input)
    with os.fdopen(fd, "rb") as f:
        if max_bytes is not None:
            data = f.read(max_bytes + 1)
            if len(data) > max_bytes:
                raise UserError(f"{what} {path} is larger than {max_bytes:,} bytes: not a file of this kind")
            return data
        return f.read()


def read_text(path: str | Path, what: str = "the file", max_bytes: int | None = None, as_input: bool = True) -> str:
    data = read_bytes(path, what, max_bytes, as_input)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise UserError(f"{what} {path} is not UTF-8 text (byte {e.start})") from None


_STRINGS = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)


def json_depth(data: bytes, block: int = 1 << 24) -> int:
    """The deepest nesting of arrays and objects in JSON `data` (strings skipped), a block
    at a time (int32 running depth: memory O(block), not 8 bytes a byte of the file)."""
    bare = np.frombuffer(_STRINGS.sub(b'""', data), np.uint8)
    deepest, depth = 0, 0
    for start in range(0, len(bare), block):
        part = bare[start : start + block]
        steps = (part == ord("[")).astype(np.int32) + (part == ord("{")) - (part == ord("]")) - (part == ord("}"))
        running = np.cumsum(steps, dtype=np.int32) + depth
        deepest, depth = max(deepest, int(running.max(initial=depth))), int(running[-1])
    return deepest


def _no_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def parse_json(data: bytes, what: str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Strict JSON (no NaN or Infinity) nested at most `max_depth` deep, else UserError."""
    if json_depth(data) > max_depth:
        raise UserError(f"{what} nests deeper than {max_depth} levels: not a file of this kind")
    try:
        return json.loads(data, parse_constant=_no_constant)
    except (ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise UserError(f"{what} is not valid JSON ({str(e).splitlines()[0]})") from None


def read_json(
    path: str | Path,
    what: str = "the file",
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
    as_input: bool = True,
) -> Any:
    """A JSON file, bounded in size and depth: every failure is one UserError line."""
    return parse_json(read_bytes(path, what, max_bytes, as_input), f"{what} {path}", max_depth)


# ---- damaged records: one schema per file kind, built from these checkers ----------------
class RecordError(ValueError):
    """A field of a record that fails its schema; the message names the field."""


def field(record: Any, key: str, where: str = "") -> Any:
    if not isinstance(record, dict):
        raise RecordError(f"{where or 'the record'} is not an object")
    if key not in record:
        raise RecordError(f"{where}{key} is missing")
    return record[key]


def integer(value: Any, name: str, low: int | None = None, high: int | None = None) -> int:
    """An int-valued JSON number (2 and 2.0, not 2.5, true or 1e999; any size of int, a
    NumPy integer too) within [low, high]."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise RecordError(f"{name} is not an integer ({_show(value)})")
    if not isinstance(value, numbers.Integral) and not (math.isfinite(value) and value == int(value)):
        raise RecordError(f"{name} is not an integer ({_show(value)})")
    value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        raise RecordError(f"{name} is out of range ({value})")
    return value


def number(value: Any, name: str) -> float:
    """A finite JSON number (an int too large for a float is not one)."""
    try:
        finite = not isinstance(value, bool | np.bool_) and isinstance(value, numbers.Real) and math.isfinite(value)
    except OverflowError:
        finite = False
    if not finite:
        raise RecordError(f"{name} is not a finite number ({_show(value)})")
    return float(value)


def string(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise RecordError(f"{name} is not a string ({_show(value)})")
    return value


def strings(value: Any, name: str) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise RecordError(f"{name} is not a list of strings ({_show(value)})")
    return value


def matrix(value: Any, name: str, shapes: tuple[tuple[int, ...], ...], *, finite: bool = True) -> np.ndarray:
    """A float64 array of one of `shapes`, every entry a number (never a string or a
    boolean) and finite; `finite=False` also takes null (read as NaN: the tool writes a
    non-finite value as null) and non-finite numbers, for a record that may hold them."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "iuf":
        array = value.astype(np.float64)
    else:
        try:
            cells = np.array(value, dtype=object)
            array = np.array([_cell(v) for v in cells.reshape(-1)], np.float64).reshape(cells.shape)
        except (TypeError, ValueError, OverflowError):
            raise RecordError(f"{name} is not a numeric array") from None
    if array.shape not in shapes:
        want = " or ".join("x".join(map(str, s)) for s in shapes)
        raise RecordError(f"{name} is {'x'.join(map(str, array.shape)) or 'a scalar'}, not {want}")
    if finite and not np.isfinite(array).all():
        raise RecordError(f"{name} holds a non-finite value")
    return array


def _cell(value: Any) -> float:
    """One entry of a `matrix`: a number (null: NaN), else TypeError."""
    if value is None:
        return math.nan
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise TypeError(value)
    return float(value)  # OverflowError for an int beyond a float


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
