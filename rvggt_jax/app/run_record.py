"""run.json: what a run did, finished or not, and how its failures are told.

`finished_record` completes the scene files' record of a run that got to its export;
`record_failure` writes the record of one that did not and turns its error into the one
line the user sees (`UserError`: the input or the machine; `InternalError`: a bug of
ours, with its traceback in run.json).
"""

import errno
import platform
import traceback
from pathlib import Path

import jax
import numpy as np

import rvggt_jax
from rvggt_jax import output_folder
from rvggt_jax import output_layout as layout
from rvggt_jax.app import InternalError, UserError
from rvggt_jax.app.interrupts import StopOnInterrupt
from rvggt_jax.app.resume import Start
from rvggt_jax.app.run_spec import Run
from rvggt_jax.app.stream_loop import Last
from rvggt_jax.files import write_json
from rvggt_jax.resources import device_memory, peak_host_rss_mib
from rvggt_jax.stream import CapacityError


def finished_record(
    run: Run, start: Start, last: Last, choice, options, stream_seconds: float, state_saved: bool
) -> dict:
    """The fields a finished run adds to the scene files' record: its settings, model,
    stream, versions, timings, memory, the saved state, and what it did with a live
    source or a map (in run.json's order). `choice`: the attention backend chosen
    (`attention_choice`); `options`: the stream's options with that backend."""
    _, peak_dev = device_memory()
    return {
        "settings": run.settings_record,
        "model": {**run.cfg.to_dict(), "parameters": sum(int(x.size) for x in jax.tree.leaves(run.params))},
        "stream": {
            "capacity": last.state.capacity,
            "state_bytes": last.state.nbytes,
            "capacity_from": start.capacity_from,
            "chunk": start.chunk,
            "dtype": options.dtype,
            "cache_dtype": options.kv_dtype,
            "policy": options.retrieval.policy,
            "bounded": options.bounded,
            "attention": choice.backend,
            "attention_choice": choice.record(),
        },
        "versions": {"rvggt_jax": rvggt_jax.__version__, "jax": jax.__version__, "python": platform.python_version()},
        "device": str(jax.local_devices()[0]),
        "timings": {"total_s": stream_seconds, **last.timings},
        "peak_memory": {
            "host_rss_mib": peak_host_rss_mib(),
            "device_peak_mib": peak_dev / 2**20 if peak_dev is not None else None,
        },
        "state_saved_to": str(run.save_state_to) if state_saved else None,
        "frames_expected": run.source.expected_frames,
        "frames_decoded": run.source.frames_decoded,
        "live": live_record(run.source, last),
        "map": map_record(run, start),
        "rerun_recording": str(run.rerun_to) if run.rerun_to is not None else None,
    }


def map_record(run: Run, start: Start) -> dict | None:
    """What a run did with a saved map (None: it made its own)."""
    if run.localize_map is not None:
        return {"localized_against": str(run.localize_map), "map_frames": int(start.state.num_frames), "changed": False}
    if run.map_from is not None:
        return {"continued": str(run.map_from), "map_frames": start.first_number}
    return None


def live_record(source, last: Last) -> dict | None:
    """A live source's counts and its latencies, arrival to outputs: median and p95 of the
    steady frames (after the first chunk; the first chunk's, compile included, apart)."""
    counts = source.live_counts()
    if counts is None:
        return None
    received, dropped = counts
    steady = last.latencies or last.first_latencies  # a run of one chunk has only those
    return {
        "received": received,
        "dropped": dropped,
        "drop_rate": dropped / received if received else None,
        "steady_drop_rate": steady_drop_rate(counts, last.counts_after_first),
        "median_latency_s": float(np.median(steady)) if steady else None,
        "p95_latency_s": float(np.percentile(steady, 95)) if steady else None,
        "latency_frames": len(steady),
        "latency_of": "steady frames" if last.latencies else "the first chunk (compile included): no other",
        "first_chunk_latency_s": float(max(last.first_latencies)) if last.first_latencies else None,
    }


def steady_drop_rate(counts: tuple[int, int], counts_after_first: tuple[int, int] | None) -> float | None:
    """Frames dropped / received after the first chunk (the compile drops every frame it
    outlasts); `counts` and `counts_after_first` are (received, dropped)."""
    if counts_after_first is None:
        return None
    received, dropped = counts[0] - counts_after_first[0], counts[1] - counts_after_first[1]
    return dropped / received if received > 0 else None


def _failure(error: BaseException, out_dir: Path, stop: StopOnInterrupt) -> tuple[str, str, BaseException]:
    """(status, reason, the error to raise) of a run that did not finish."""
    if isinstance(error, KeyboardInterrupt):
        return "interrupted", f"aborted by a second {stop.signal_name}", error
    if isinstance(error, UserError | CapacityError):
        return "failed", str(error), error
    if isinstance(error, OSError):
        where = f" writing {error.filename}" if error.filename else ""
        if error.errno == errno.ENOSPC:  # the device of the file it was writing, where known
            folder = Path(error.filename).parent if error.filename else out_dir
            reason = f"no space left on the device of {folder}{where}"
        else:
            reason = f"{error.strerror or error}{where}"
        return "failed", reason, UserError(reason)
    reason = f"internal error ({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})"
    return "failed", reason, InternalError(f"{reason}; a bug of rvggt: please report it with {out_dir}/run.json")


def record_failure(
    out_dir: Path,
    error: BaseException,
    owned: list[str],
    written: list[str],
    previous: list[str],
    frames: int,
    first: int,
    stop: StopOnInterrupt,
) -> tuple[BaseException, bool]:
    """run.json of a run that did not finish, and (the error to raise, whether run.json
    was written): a signal's abort as it is; the user's input or the machine (OSError: a
    full disk, a vanished folder) as one UserError line; anything else, a bug of ours,
    as one InternalError line. `frames`: those streamed; `first`: the stream number of
    this run's first frame; `previous`: the earlier run's files not yet removed."""
    status, reason, raised = _failure(error, out_dir, stop)
    record = {
        "status": status,
        "interrupted": status == "interrupted",
        "reason": reason,
        "frames": 0,  # none exported as a whole (cameras, points): the depth maps streamed are in `written`
        "frames_streamed": frames,
        "first_frame": first,
        "signal": stop.signal_name if stop.signum else None,
        "owned": owned,
        "written": sorted({*written, layout.RUN}),
        "previous": previous,
    }
    if isinstance(raised, InternalError):
        record["traceback"] = traceback.format_exception(error)
    try:
        write_json(out_dir / layout.RUN, record)
    except OSError:
        return raised, False  # a full disk may not take even this: the one-line error still says why
    return raised, True


def close_journal(manifest: output_folder.Manifest) -> None:
    try:
        manifest.close_journal()
    except OSError:
        pass  # a journal left behind is listed nowhere, and harms nothing
