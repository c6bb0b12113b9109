"""The one owner of a run's output folder (`--out`): every file the tool writes, makes or
removes goes through it (`files.atomic_write`, `files.make_dirs`, `files.remove` consult
the folder installed with `OutputFolder.owning()`).

It enforces, by mechanism rather than case by case:
- nothing is written or removed outside `--out` (resolved once, symlinks included), except
  the files named on the command line for it (`--save-state`, `--rerun`);
- nothing is written through a symbolic link found inside `--out`;
- no input (the video or image folder, the weights, `--config`, `--resume`) is ever
  written over, whatever its spelling, `..`, symlink or hard link: inputs are compared by
  identity (device and inode), input folders by their resolved paths;
- one run at a time per folder: an advisory `flock` on the folder itself, held for the
  whole run (the kernel releases it when the process dies, even by kill -9, so a stale
  lock never blocks a rerun, and no lock file is left behind).

It also holds the contract between runs on one folder (`prepare`): the names a run
writes, how a later `--overwrite` knows an earlier run's files (exactly those its run.json
lists under `written` and `previous`, and in the journal a running run appends each file
to before its rename: `Manifest`), and that nothing else is ever removed.

Every check of a path walks it as the kernel resolves it (`walk_as_kernel`), and every file
read by the run, named by a flag or not (`rvggt_jax.reading`), is an input it never writes.
"""

import contextlib
import fcntl
import json
import os
import re
import secrets
import stat
import tempfile
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path, PurePath

from rvggt_jax import files, reading
from rvggt_jax import output_layout as layout
from rvggt_jax.errors import UserError


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino


class OutputFolder:
    """`root`: the output folder; `inputs`: every path the run reads (missing ones are
    ignored); `targets`: files outside `root` the user named for writing; `source`: the
    input the frames come from (a video, an image folder or a glob's pattern).

    Folders are compared by identity (device and inode) as files are, so another spelling,
    a symlink or a bind mount of an input folder is that folder. --out may not hold the
    source nor lie in a source folder, and where the source is a glob, the run may write
    nothing the glob would read as a frame next time (its preview.png, depth/*.png)."""

    def __init__(
        self,
        root: str | Path,
        inputs: Iterable[str | Path | None] = (),
        targets: Iterable = (),
        source: str | Path | None = None,
        replaceable: Iterable[str | Path | None] = (),
    ):
        self.given = Path(root)
        self.root = Path(os.path.realpath(root))
        self._input_files: set[tuple[int, int]] = set()
        self._input_dirs: dict[tuple[int, int], str] = {}  # identity -> the name given
        for p in [*inputs, source]:
            if p is None or not Path(p).exists():
                continue
            if Path(p).is_dir():  # the folder by identity, its files by identity (a hard link elsewhere too)
                self._input_dirs[_identity(Path(p))] = str(p)
                with os.scandir(p) as entries:
                    self._input_files |= {_identity(Path(e.path)) for e in entries if e.is_file()}
            else:
                self._input_files.add(_identity(Path(p)))
        # What --out may not hold: the input folders, and a video given as the source.
        self._holdable = [*self._input_dirs.values(), *([str(source)] if source and Path(source).is_file() else [])]
        is_glob = source is not None and not Path(source).exists() and any(c in str(source) for c in "*?[")
        self._pattern = os.path.abspath(source) if is_glob else None
        self._given_source = str(source)
        # Files inside --out this run may replace: an earlier run's, listed in its run.json
        # (`prepare` adds them), and those this run writes itself.
        self._ours: set[Path] = set()
        self._targets = {Path(os.path.realpath(t)) for t in targets if t is not None}
        # Inputs read whole before the run that it may then replace, by a rename (a state
        # continued into its own file: --resume X --save-state X).
        self._replaceable = {_identity(Path(p)) for p in replaceable if p is not None} - {None}
        for t in targets:
            if t is not None:
                self.check(t, "write")
                files.check_target(t)
        self._lock_fd: int | None = None
        self.made: list[Path] = []

    def _input_folder_of(self, real: Path) -> str | None:
        """The input folder `real` (resolved) is or lies in, by identity, else None."""
        for folder in (real, *real.parents):
            name = self._input_dirs.get(_identity(folder))
            if name is not None:
                return name
        return None

    def check_root(self) -> None:
        """--out itself, before anything is made: a folder (or to be made), not in an input
        folder, not holding the source, and not where the source's glob would read the
        run's images (one-line UserError)."""
        if self.given.exists() and not self.given.is_dir():
            raise UserError(f"--out {self.given} exists and is not a folder")
        inside = self._input_folder_of(self.root)
        if inside is not None:
            raise UserError(f"--out {self.given} must be outside the input {inside}")
        held = [name for name in self._holdable if self.root in Path(os.path.realpath(name)).parents]
        if held:
            raise UserError(f"--out {self.given} holds the input {held[0]}; choose a folder beside it")
        if self._pattern is not None:
            for name in ("preview.png", "depth/000000.png", "images/frame.png"):  # images a run writes
                if PurePath(self.root / name).match(self._pattern):
                    raise UserError(
                        f"--out {self.given}: the input {self._given_source} would read the run's {name} "
                        "as a frame next time; choose another folder"
                    )

    # ---- the rule ------------------------------------------------------------------
    def check(self, path: str | Path, action: str = "write") -> Path:
        """`path` if the run may `action` ("write", "mkdir", "remove") it, else UserError."""
        path = Path(path)
        self._no_links_inside(path, action)
        real = Path(os.path.realpath(path))
        inside = real == self.root or self.root in real.parents
        if not inside and real not in self._targets:
            raise UserError(f"refusing to {action} {path}: it is outside --out {self.given}")
        replacing = action == "write" and _identity(real) in self._replaceable and real in self._targets
        if (self.is_input(real) and not replacing) or self._input_folder_of(real) is not None:
            raise UserError(f"refusing to {action} {path}: it is an input of this run")
        if action == "write" and inside and real != self.root and not real.name.startswith(".rvggt-"):
            if os.path.lexists(real) and real not in self._ours:
                raise UserError(
                    f"refusing to replace {path}: no run of ours wrote it (it is not in the earlier run.json); "
                    "move it or choose another --out"
                )
            self._ours.add(real)  # this run's own from now on (run.json, written more than once)
        return path

    def allow_replacing(self, paths: Iterable[Path]) -> None:
        """The earlier run's files (its run.json's list): this run may write over them."""
        self._ours |= {Path(os.path.realpath(p.parent)) / p.name for p in paths}

    def is_input(self, path: str | Path) -> bool:
        """Whether `path` is one of this run's input files, named by a flag or read without
        one (`reading`), by identity."""
        identity = _identity(Path(path))
        return identity is not None and (identity in self._input_files or reading.is_input(identity))

    def _no_links_inside(self, path: Path, action: str) -> None:
        """Walks `path` as the kernel resolves it (`walk_as_kernel`: a link's target before a
        ".." after it): a symbolic link met once the walk is inside --out is refused,
        however the path is spelled (through --out as given, its resolved form, links
        outside it, "lnk/.." inside it)."""

        def refuse(step: Path, current: Path) -> None:
            if current == self.root or self.root in current.parents:
                raise UserError(f"refusing to {action} {path}: {step} inside --out is a symbolic link")

        walk_as_kernel(path, refuse)

    # ---- the lock ------------------------------------------------------------------
    def lock(self, shared: bool = False) -> None:
        """Takes the folder's lock (the folder made if missing) or refuses in one line with
        the pid of the run that holds it. The lock is an advisory `flock` on the folder
        itself: nothing is left in it, and the kernel drops it when the process dies."""
        self.check_root()
        try:
            self.made = make_folders(self.root)
            fd = os.open(self.root, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as e:
            raise UserError(f"cannot use --out {self.given}: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise UserError(
                f"--out {self.given} is in use by another rvggt run (pid {self._holder()}); "
                "wait for it to end or choose another --out"
            ) from None
        except OSError as e:  # a filesystem without flock (some network mounts): go on, and say so
            warnings.warn(f"cannot lock --out {self.given} ({e.strerror}): two runs on it could mix", stacklevel=2)
        self._lock_fd = fd

    def _holder(self) -> str:
        """The pid in the folder's run.json (the running run writes it first), or "unknown"."""
        try:
            pid = reading.read_json(self.root / layout.RUN, layout.RUN, as_input=False).get("pid")
        except (UserError, AttributeError):
            pid = None
        return str(pid) if isinstance(pid, int) else "unknown"

    def unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    @contextlib.contextmanager
    def owning(self) -> Iterator["OutputFolder"]:
        """Locked, and the guard of every write, mkdir and removal, for the block. A block
        that fails before writing anything leaves no folder behind that it made."""
        self.lock()
        try:
            with files.guarded_by(self.check):
                yield self
        except BaseException:
            remove_empty(self.made)
            raise
        finally:
            self.unlock()


def walk_as_kernel(path: str | Path, on_link=None) -> Path:
    """`path` resolved component by component as the kernel resolves it: a symbolic link is
    replaced by its target before the components after it, so "lnk/.." is the parent of
    the link's target, not the folder holding the link (os.path.abspath collapses ".." as
    text first). `on_link(link, folder)` is called for each link met, with the resolved
    folder holding it. Stops where the path does not exist yet (nothing more to follow)."""
    path = Path(path)
    pending = list(path.parts[1:]) if path.is_absolute() else [*Path(os.getcwd()).parts[1:], *path.parts]
    current, hops = Path("/"), 0
    while pending:
        part = pending.pop(0)
        if part in ("", "."):
            continue
        if part == "..":
            current = current.parent
            continue
        step = current / part
        try:
            is_link = stat.S_ISLNK(os.lstat(step).st_mode)
        except OSError:  # missing (to be made) or unreadable (the write itself will say why)
            return Path(step, *pending)
        if is_link:
            hops += 1
            if on_link is not None:
                on_link(step, current)
            if hops > 40:  # the kernel's ELOOP
                return Path(step, *pending)
            target = Path(os.readlink(step))
            pending = [*target.parts[1:], *pending] if target.is_absolute() else [*target.parts, *pending]
            current = Path("/") if target.is_absolute() else current
            continue
        current = step
    return current


def make_folders(path: Path) -> list[Path]:
    """mkdir -p `path`; the folders it made, outermost first (for `remove_empty`)."""
    missing = [p for p in (path, *path.parents) if not os.path.lexists(p)]
    path.mkdir(parents=True, exist_ok=True)
    return missing[::-1]


def remove_empty(made: list[Path]) -> None:
    """Removes the folders `make_folders` made, innermost first, while they are empty
    (a run refused before it wrote anything leaves no folder behind)."""
    for folder in reversed(made):
        try:
            folder.rmdir()
        except OSError:
            return


# ---- the contract between runs on one folder ------------------------------------
RUN_FILES = layout.FILES
RUN_FOLDERS = layout.FOLDERS


# While a run streams, each file it writes is appended to this journal (one JSON string a
# line, before the rename), which its run.json names: a run killed before its final record
# (kill -9, a power cut) still leaves the exact list of its files for the next --overwrite.
JOURNAL = ".rvggt-written"


def _entry(value, out: Path, where: str) -> Path:
    """The path of one listed file, a plain relative name inside `out` (no "..", ".",
    absolute or empty part), else RecordError: a forged or damaged record. (String tests
    only: a record of millions of names is checked in seconds.)"""
    name = reading.string(value, where)
    if not name or "\0" in name or name.startswith("/") or any(q in ("", ".", "..") for q in name.split("/")):
        raise reading.RecordError(f"{where} names {name!r}, not a file inside the folder")
    return out / name


def _journal_entries(out: Path, name: str) -> list[Path]:
    """The files a journal lists (a missing journal lists none; an unfinished last line is
    a write that never happened)."""
    if not isinstance(name, str) or not re.fullmatch(re.escape(JOURNAL) + r"\.[0-9a-f]{8}", name):
        raise reading.RecordError(f"journal names {name!r}, not a journal of ours")
    journal = out / name
    if not os.path.lexists(journal):
        return []
    data = reading.read_bytes(journal, "the journal", max_bytes=reading.MAX_JSON_BYTES, as_input=False)
    lines = data.split(b"\n")[:-1]  # after the last newline: an interrupted append
    found = [journal]
    for n, line in enumerate(lines, 1):
        found.append(_entry(reading.parse_json(line, f"{journal} line {n}"), out, f"{journal.name} line {n}"))
    return found


class Manifest:
    """Every file a run commits inside its folder, in order (installed with
    `files.recording_commits(manifest.committed)`: each one is recorded before its rename),
    appended to the run's journal too once `open_journal` has made it."""

    def __init__(self, out_dir: Path):
        self.out_dir, self._root = Path(out_dir), Path(os.path.realpath(out_dir))
        self.journal = f"{JOURNAL}.{secrets.token_hex(4)}"  # the running run.json names it before it exists
        self._names: dict[str, None] = {}
        self._fd: int | None = None

    def open_journal(self) -> None:
        path = files.checked(self.out_dir / self.journal)
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | os.O_NOFOLLOW, 0o666)

    def committed(self, path: Path) -> None:
        real = Path(os.path.realpath(Path(path).parent)) / Path(path).name
        if self._root not in real.parents:
            return  # a named file outside --out (--save-state)
        name = real.relative_to(self._root).as_posix()
        self._names[name] = None
        if self._fd is not None:
            os.write(self._fd, (json.dumps(name) + "\n").encode())

    def names(self) -> list[str]:
        """The files committed that are there now (one interrupted at its rename is not)."""
        return [n for n in self._names if os.path.lexists(self.out_dir / n)]

    def close_journal(self) -> None:
        """Once the final run.json lists every file: the journal goes."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
            files.remove(self.out_dir / self.journal)


def earlier_run_files(out: Path) -> tuple[list[Path], set[str]] | None:
    """(the files an earlier run of ours recorded writing, the top-level names it owns),
    from its run.json: exactly the files listed under `written` and `previous` (the
    unfinished predecessor's, not yet removed) and in the `journal` it names, never files
    found by a pattern. None: no run.json there. A damaged or forged record (not our
    schema, a name outside the folder) is one UserError line, and nothing is removed."""
    if not os.path.lexists(out / layout.RUN):
        return None
    try:
        record = reading.read_json(out / layout.RUN, layout.RUN, as_input=False)
        found = [
            _entry(w, out, f"{key}[{i}]")
            for key in ("written", "previous")
            for i, w in enumerate(reading.strings(record.get(key, []), key) if isinstance(record, dict) else [])
        ]
        if not isinstance(record, dict):
            raise reading.RecordError("it is not an object")
        owned = reading.strings(record.get("owned", []), "owned")
        if record.get("journal") is not None:
            found += _journal_entries(out, record["journal"])
    except (UserError, reading.RecordError) as e:
        raise UserError(
            f"--overwrite: {out / 'run.json'} is damaged or not ours ({e}); nothing was removed: "
            "move the folder's files or choose another --out"
        ) from None
    found.append(out / layout.RUN)
    names = {PurePath(f.relative_to(out)).parts[0] for f in found} | set(owned) | {layout.RUN}
    return list(dict.fromkeys(found)), names


_FRAME_FILE = re.compile(r"[0-9]{6,}(\.png|_conf\.npy)")  # depth/'s names, as DepthSink makes them


def _refuse_what_the_run_cannot_write(out: Path, ours: set[Path]) -> None:
    """Before any compute, where the run writes (its file names at the top, the files in
    its folders) and no earlier run of ours wrote (`ours`, its run.json's list): a FIFO,
    device, socket, folder or symbolic link at one of its file names, or a file under a
    name of depth/ (NNNNNN.png, NNNNNN_conf.npy) is refused in one line. A write there
    would fail (or be refused: no file of yours is replaced) only once the stream reached it."""
    candidates = [(out / n, True) for n in RUN_FILES]
    for name in RUN_FOLDERS:
        if (out / name).is_dir() and not (out / name).is_symlink():
            for root, folders, found in os.walk(out / name):
                candidates += [(Path(root) / f, False) for f in [*found, *folders] if os.path.islink(Path(root) / f)]
                candidates += [(Path(root) / f, False) for f in found]
    for path, run_file in candidates:
        try:
            mode = os.lstat(path).st_mode
        except OSError:
            continue
        plain = stat.S_ISREG(mode) or stat.S_ISLNK(mode) or (stat.S_ISDIR(mode) and not run_file)
        if plain and path in ours:  # the earlier run's own (a FIFO or device never is: it cannot be replaced)
            continue
        frame_file = path.parent == out / "depth" and _FRAME_FILE.fullmatch(path.name)
        if not (stat.S_ISREG(mode) or (stat.S_ISDIR(mode) and not run_file)) or frame_file:
            what = "a file no run of ours wrote" if stat.S_ISREG(mode) else reading.kind_of(mode)
            what = "a symbolic link" if stat.S_ISLNK(mode) else what
            raise UserError(
                f"--out {out} holds {path.relative_to(out)}, {what}, where the run writes its files; "
                "move it or choose another --out"
            )


def prepare(out: Path, overwrite: bool, folder: "OutputFolder | None" = None) -> list[Path]:
    """Checks `--out` before any compute (under the run's lock, through its guard, which
    has checked the folder against the inputs: `OutputFolder.check_root`): a folder that
    can be written; a non-empty one needs --overwrite, and then holds only files an
    earlier rvggt run recorded in its run.json besides names we would never write (a name
    we write that no run of ours wrote is refused). Nothing is removed here: the earlier
    run's files are returned, for the new run to remove once its first chunk is done.
    `folder`: the run's own (`owning`), whose inputs are never among them."""
    previous: list[Path] = []
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"output folder {out} exists and is not empty (pass --overwrite)")
        ours, owned = earlier_run_files(out) or ([], set())
        # A listed file this run reads (a state saved in --out, resumed from now) stays.
        reads = folder.is_input if folder is not None else lambda p: False
        listed = [p for p in ours if (p.is_file() or p.is_symlink()) and not reads(p)]
        previous = [files.checked(path, "remove") for path in listed]
        if folder is not None:
            folder.allow_replacing(ours)
        clash = [n for n in (*RUN_FILES, *RUN_FOLDERS) if os.path.lexists(out / n) and n not in owned]
        if clash:
            raise UserError(
                f"--out {out} holds {', '.join(clash)} that no earlier rvggt run recorded writing; "
                "move it or choose another --out"
            )
        _refuse_what_the_run_cannot_write(out, set(ours))
    try:  # a new file of a fresh name (O_EXCL): an existing file or link is never opened
        files.checked(out / ".rvggt-write-test")
        fd, probe = tempfile.mkstemp(dir=out, prefix=".rvggt-write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UserError(f"cannot write to --out {out}: {e.strerror or e}") from None
    return previous


def refuse_output_names(out: Path, *named) -> None:
    """A file named for writing (`named`: (flag, path or None) pairs: --save-state, --rerun)
    may lie inside --out, but not on a name the run writes itself (run.json, points.ply,
    depth/...), nor on another named file, however spelled (a link, a hard link): one would
    replace the other."""
    root = Path(os.path.realpath(out))
    seen: dict = {}
    for flag, path in named:
        if path is None:
            continue
        real = Path(os.path.realpath(path))
        if root in real.parents and real.relative_to(root).parts[0] in (*RUN_FILES, *RUN_FOLDERS):
            raise UserError(f"{flag} {path} is one of the run's own outputs in --out; choose another name")
        for key in (real, _identity(real)):
            if key is not None and key in seen:
                first = " ".join(map(str, seen[key]))
                raise UserError(f"{first} and {flag} {path} name the same file; give each its own")
        seen |= {key: (flag, path) for key in (real, _identity(real)) if key is not None}


def owning(out: Path, inputs, targets=(), source=None, replaceable=()):
    """The run's output folder: locked, guarding every write (a context manager)."""
    return OutputFolder(out, inputs=inputs, targets=targets, source=source, replaceable=replaceable).owning()


def check_export_names(out: Path, frames: dict[str, str]) -> None:
    """The export names of the input's frames (`frames`: input name -> its
    `exports.colmap_image_name`, known up front for an image list) fit the filesystem's
    NAME_MAX and are distinct, so a name the export cannot write, or two frames on one image
    (a.jpg and a.png, or img.png of two folders), is refused before any compute."""
    limit = files.name_max(out)
    seen: dict[str, str] = {}
    for given, name in frames.items():
        if len(os.fsencode(name)) > limit:
            raise UserError(
                f"cannot write the frame image {name[:40]}... into {out}: its name is longer than the {limit} "
                "bytes allowed; rename the input frame"
            )
        if name in seen:
            raise UserError(f"the input frames {seen[name]} and {given} would both be exported as {name}; rename one")
        seen[name] = given


def check_state_file(path: str | None):
    """--save-state must name a file in an existing, writable folder, where a file can be
    written (`files.check_target`: not a folder, device or FIFO; a name that fits):
    checked before the compute."""
    if path is None:
        return
    target = Path(path)
    files.check_target(target)  # first: a name too long makes every other look-up fail
    if not target.parent.is_dir():
        raise UserError(f"--save-state {path}: folder {target.parent} does not exist")


class PreviousRun:
    """An earlier run's files in out_dir (listed by its run.json, from `prepare`), until
    this run removes them: `left` holds those not yet removed (a failure midway records
    them, so the next --overwrite still knows them)."""

    def __init__(self, out_dir: Path, paths: Iterable[Path]):
        self.out_dir, self.left = Path(out_dir), [Path(p) for p in paths]

    def names(self) -> list[str]:
        return [p.relative_to(self.out_dir).as_posix() for p in self.left]

    def remove(self, needed: set[str], written: list[str]) -> None:
        """Once the new run's first files are written: the earlier run's files, then the
        folders they leave empty that the new run does not write (`needed`: the folders it
        writes, relative to out_dir), deepest first: a folder still holding anything (a
        file of yours) stays. A file the new run has already written under the same name
        (`written`) is its own now and stays."""
        mine = set(written)
        folders: set[Path] = set()
        while self.left:
            path = self.left[0]
            if (path.is_file() or path.is_symlink()) and path.relative_to(self.out_dir).as_posix() not in mine:
                files.remove(path)
            folders |= {f for f in path.parents if self.out_dir in f.parents}
            self.left.pop(0)
        for folder in sorted(folders, key=lambda f: len(f.parts), reverse=True):
            name = folder.relative_to(self.out_dir).as_posix()
            if name not in needed and folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
                files.remove(folder)
