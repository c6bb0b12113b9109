"""`rvggt batch`: many videos or folders, one output folder each, over N processes.

The processes are JAX's multi-controller runtime (`jax.distributed.initialize`: given
`--coordinator HOST:PORT --num-processes N --process-id I`, or detected from a cluster
launcher such as SLURM); nothing here schedules work beyond a deterministic split:
process i of N takes inputs i, i + N, i + 2N, ... of the sorted list. Each process loads
the weights once and reconstructs its share; a failing input is recorded (one line: which
input, why) and the batch goes on; an input whose output folder already holds a finished
run.json is skipped, so a re-run resumes. Every process writes its statuses to
OUT/.batch/process-I.json; after a barrier, process 0 writes OUT/batch.json.
"""

import glob as globlib
import os
import re
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from rvggt_jax import output_layout as layout
from rvggt_jax import reading
from rvggt_jax.app import UserError
from rvggt_jax.files import make_dirs, write_json

BATCH_FILES = ("batch.json", ".batch")  # the batch's own names in --out: no input's folder


def list_inputs(specs: list[str]) -> list[str]:
    """The inputs named by `specs`: a .txt file lists one input per line (# comments),
    a glob expands, anything else is one input; sorted, duplicates removed."""
    found = []
    for spec in specs:
        path = Path(spec)
        if path.is_file() and path.suffix == ".txt":
            lines = [ln.strip() for ln in reading.read_text(path, "the input list", max_bytes=64 * 2**20).splitlines()]
            found += [ln for ln in lines if ln and not ln.startswith("#")]
        elif not path.exists() and any(c in spec for c in "*?["):
            found += sorted(globlib.glob(spec))
        else:
            found.append(spec)
    if not found:
        raise UserError(f"no inputs in {' '.join(specs)}")
    unique: dict[str, str] = {}  # one input under two spellings (a link, ./A and A) is one
    for spec in sorted(found):
        unique.setdefault(os.path.realpath(spec) if os.path.exists(spec) else spec, spec)
    return sorted(unique.values())


def _folder_names(spec: str) -> tuple[str, str]:
    """(short, full) folder names of an input: a video's file name without and with its
    extension (a folder's own name twice), made filesystem-safe."""
    name = Path(spec.rstrip("/")).name
    if name in ("", ".", ".."):  # "dir/.." names the folder it resolves to
        name = Path(spec).resolve().name or "input"
    short = Path(name).stem if Path(spec).is_file() and Path(name).stem else name
    return tuple(re.sub(r"[^A-Za-z0-9._-]+", "_", n) for n in (short, name))


def output_names(inputs: list[str]) -> dict[str, str]:
    """Each input's output folder name: a folder's own name, a video's file name without
    its extension (clip2.mp4 -> clip2/); inputs that would share a name keep their
    extension (clip.mp4 -> clip.mp4/, clip.mov -> clip.mov/). Two that still share one are
    an error (say which)."""
    candidates = {spec: _folder_names(spec) for spec in inputs}
    shorts = Counter(short for short, _ in candidates.values())
    names = {spec: short if shorts[short] == 1 else full for spec, (short, full) in candidates.items()}
    counts = Counter(names.values())
    clashes = sorted(n for n, c in counts.items() if c > 1)
    if clashes:
        raise UserError(f"inputs with the same name would share an output folder: {clashes}")
    return names


def _folder_of(out_root: Path, spec: str, name: str) -> Path:
    """Where the input's run is: a finished run of this very input under either of its names
    (the names depend on the other inputs, and earlier releases kept the extension), else `name`."""
    short, full = _folder_names(spec)
    for candidate in dict.fromkeys((name, short, full)):
        record = finished(out_root / candidate)
        if record is None:
            continue
        settings = record.get("settings") or {}
        if settings.get("input") == spec:  # recorded since the names change with the other inputs
            return out_root / candidate
        if "input" not in settings and candidate == full and spec in (settings.get("inputs") or []):
            return out_root / candidate  # an earlier release's run: under the full name
    return out_root / name


def share(inputs: list[str], process_id: int, num_processes: int) -> list[str]:
    """This process's deterministic part of the sorted inputs."""
    return inputs[process_id::num_processes]


def finished(out_dir: Path) -> dict | None:
    """The run record of a finished (not interrupted) run in `out_dir`, or None (none
    there, another status, or a damaged record: that input runs again, and its run's
    --overwrite then says what is wrong with the folder)."""
    if not (out_dir / layout.RUN).is_file():
        return None
    try:
        record = reading.read_json(out_dir / layout.RUN, layout.RUN, as_input=False)
    except UserError:
        return None
    if not isinstance(record, dict) or record.get("status") != "done":
        return None
    for key in ("settings", "timings"):  # what the batch reads of it
        if not isinstance(record.get(key) or {}, dict):
            return None
    return record


def run_share(
    inputs: list[str],
    out_root: Path,
    process_id: int,
    num_processes: int,
    reconstruct_one: Callable[[str, Path], dict],
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Reconstructs this process's share; returns one status per input of the share
    (also written to out_root/.batch/process-I.json after each input)."""
    names = output_names(inputs)  # of all inputs: the same in every process
    statuses = []
    status_file = out_root / ".batch" / f"process-{process_id}.json"
    make_dirs(status_file.parent)
    for spec in share(inputs, process_id, num_processes):
        out_dir = _folder_of(out_root, spec, names[spec])
        done = finished(out_dir)
        t0 = time.perf_counter()
        if done is not None:  # its time is the one it took when it ran
            took = (done.get("timings") or {}).get("total_s")
            status = {"input": spec, "status": "skipped (finished before)", "frames": done.get("frames")}
        else:
            try:
                record = reconstruct_one(spec, out_dir)
                status = {"input": spec, "status": "done", "frames": record["frames"]}
            except UserError as e:
                status = {"input": spec, "status": "failed", "error": str(e)}
            except Exception as e:  # noqa: BLE001 - one bad input must not stop the batch
                status = {"input": spec, "status": "failed", "error": f"{type(e).__name__}: {e}".splitlines()[0]}
        seconds = took if done is not None and isinstance(took, int | float) else time.perf_counter() - t0
        status.update(output=str(out_dir), seconds=round(seconds, 3), process=process_id)
        log(
            f"[process {process_id}] {spec}: {status['status']}"
            + (f" ({status['error']})" if "error" in status else "")
        )
        statuses.append(status)
        write_json(status_file, {"process": process_id, "inputs": statuses})
    return statuses


def merge(out_root: Path, inputs: list[str], num_processes: int) -> dict:
    """batch.json from every process's status file (process 0, after the barrier)."""
    by_input = {}
    for i in range(num_processes):
        status_file = out_root / ".batch" / f"process-{i}.json"
        try:
            part = reading.read_json(status_file, "a process's statuses", as_input=False)
            by_input.update({s["input"]: s for s in part["inputs"] if isinstance(s.get("status"), str)})
        except (UserError, KeyError, TypeError, AttributeError):
            pass  # its inputs show as missing
    rows = [by_input.get(s, {"input": s, "status": "missing (its process did not report)"}) for s in inputs]
    summary = {
        "inputs": rows,
        "done": sum(r["status"] == "done" for r in rows),
        "skipped": sum(r["status"].startswith("skipped") for r in rows),
        "failed": sum(r["status"] == "failed" for r in rows),
        "processes": num_processes,
    }
    write_json(out_root / "batch.json", summary)
    return summary
