"""`rvggt reconstruct`: frames in, point cloud, cameras and depth maps out.

One run, top to bottom (`reconstruct(run)`), each step in the module that owns it:
  1. `resume.start`: a resumed state or map checked against the input, the first frame
     read, the stream's memory fitted to the machine (`memory_fit`);
  2. `resume.choose_backend`: the attention backend (measured once per machine and shape
     class; a resumed stream keeps its own);
  3. `stream_loop.StreamLoop`: the chunk driver (`rvggt_jax.driver`) streams the frames,
     overlapping the device with this host work; every finished frame goes to each sink
     of `app.sinks` (points spooled to disk, depth maps, COLMAP images, viewer, Rerun),
     so neither the stream nor the export grows with the input's length;
  4. `scene_files.write_scene`: cameras, trajectory, retrieval, the capped point cloud,
     COLMAP, GLB, preview; then the saved state and run.json (`run_record`).
Signals are `interrupts.StopOnInterrupt`'s; every way out of step 3 or 4 finishes
run.json (`run_record.record_failure`).
"""

import dataclasses
import os
import time

from rvggt_jax import files, output_folder
from rvggt_jax import output_layout as layout
from rvggt_jax.app import UserError, exports, resume, run_record, sinks
from rvggt_jax.app.interrupts import StopOnInterrupt
from rvggt_jax.app.run_spec import OutputSettings, Run
from rvggt_jax.app.scene_files import write_scene
from rvggt_jax.app.stream_loop import StreamLoop
from rvggt_jax.files import make_dirs, write_json

__all__ = ["OutputSettings", "Run", "reconstruct"]


def reconstruct(run: Run) -> dict:
    """Runs the stream over `run.source` and writes every export into `run.out_dir`.

    Returns the run record (also written as run.json). A first Ctrl-C (SIGINT, or any of
    `StopOnInterrupt.SIGNALS`) finishes the chunk in flight and stops there: everything
    finished is exported and a saved state holds exactly the exported frames. A second
    one aborts at once: the finished frames are still exported, but no state is saved
    (the one matching them was handed to the aborted chunk).
    """
    stop = StopOnInterrupt(run.log)  # from the start: a Ctrl-C while loading or compiling is handled too
    recording = None
    ok = False
    try:
        if run.rerun_to is not None:
            from rvggt_jax.app.rerun_log import RerunLog

            recording = RerunLog(run.rerun_to)
        record = _run(run, stop, recording)
        ok = True
        return record
    finally:
        if recording is not None:  # closed by _run before its final record; else the partial goes
            recording.close(keep=ok)
        stop.restore()


@dataclasses.dataclass
class _Folder:
    """What this run has of its output folder: the folders it made (`owned`), every file
    it committed (`manifest`), the earlier run's files not yet removed (`previous`) and
    the writer of its per-frame files (`written`)."""

    owned: list[str]
    manifest: output_folder.Manifest
    previous: output_folder.PreviousRun
    written: sinks.Written


def _run(run: Run, stop: StopOnInterrupt, recording) -> dict:
    """`reconstruct` with its interrupt handler `stop` installed."""
    make_dirs(run.out_dir)
    start = resume.start(run)
    try:  # before anything is written: an explicit backend that cannot run is refused here
        choice = resume.choose_backend(run, start)
    except ValueError as e:
        raise UserError(str(e)) from None
    run.log(f"attention: {choice.backend} ({choice.describe()})")
    # The folders this run makes are recorded before anything goes in them, so a later
    # --overwrite knows them as ours even if this run is killed.
    folder = _Folder(
        owned=[name for name in output_folder.RUN_FOLDERS if not (run.out_dir / name).exists()],
        manifest=output_folder.Manifest(run.out_dir),
        previous=output_folder.PreviousRun(run.out_dir, run.previous),
        written=sinks.Written(run.out_dir),
    )
    frame_sinks: list[sinks.Sink] = []
    if run.settings.depth_maps:  # before run.json: a folder that cannot be made leaves the previous record
        frame_sinks.append(sinks.DepthSink(folder.written))
    if run.settings.colmap_images:
        frame_sinks.append(sinks.ColmapImageSink(folder.written))
    running = {"status": "running", "pid": os.getpid(), "owned": folder.owned, "written": []}
    write_json(
        run.out_dir / layout.RUN, {**running, "journal": folder.manifest.journal, "previous": folder.previous.names()}
    )
    loop = StreamLoop(
        run,
        start,
        dataclasses.replace(run.options, attention=choice.backend),
        frame_sinks,
        stop,
        folder.previous,
        folder.manifest,
    )
    try:  # from here every way out finishes run.json
        with files.recording_commits(folder.manifest.committed):
            record = _stream_and_export(run, stop, recording, start, choice, loop, folder)
    except BaseException as error:
        first = start.first_number + start.skip
        failure, recorded = run_record.record_failure(
            run.out_dir,
            error,
            folder.owned,
            folder.manifest.names(),
            folder.previous.names(),
            loop.frames_streamed,
            first,
            stop,
        )
        if recorded:  # else the running run.json, naming the journal, is the only list of the files
            run_record.close_journal(folder.manifest)
        raise failure from None
    run_record.close_journal(folder.manifest)  # the final run.json lists every file
    return record


def _stream_and_export(
    run: Run, stop: StopOnInterrupt, recording, start, choice, loop: StreamLoop, folder: _Folder
) -> dict:
    """`_run` from its running run.json on: streams, exports, saves the state and writes
    the final run.json (whose `written` is the manifest's: every file committed)."""
    folder.manifest.open_journal()
    spool = None
    try:
        spool = exports.PointSpool(run.out_dir)
        loop.sinks.insert(0, sinks.PointSink(spool))
        if run.view is not None:
            loop.sinks.append(sinks.ViewerSink(run.view))
        if recording is not None:
            loop.sinks.append(sinks.RerunSink(recording))
        t_start = time.perf_counter()
        streamed, last = loop.run()
        run.log(f"exporting {len(streamed.names)} frames, {spool.count:,} points kept ...")
        record = write_scene(streamed, spool, run.settings, folder.written)
        # A second signal swallowed in a callback during the export, found only now: every
        # file is written, so the record says so (interrupted), but no state is saved.
        aborted, stop.aborted = stop.aborted, False
        held = start.first_number + start.skip + len(streamed.names)  # frames the saved state holds
        saved = not aborted and resume.save_final_state(run, start, last.state, last.frame, held, choice.backend)
        run.source.close()  # before its counts are read: a run stopped early leaves a frame pending
        interrupted = last.interrupted or aborted
        seconds = time.perf_counter() - t_start
        record.update(
            {
                "interrupted": interrupted,
                "interrupted_after_frame": streamed.numbers[-1] if interrupted else None,
                "signal": stop.signal_name if stop.signum else None,
                **run_record.finished_record(run, start, last, choice, loop.options, seconds, saved),
            }
        )
        if recording is not None:  # finished under its name before the record says so
            recording.close(keep=True)
        record["written"] = sorted({*folder.manifest.names(), layout.RUN})
        record["owned"] = folder.owned
        record["status"] = "interrupted" if interrupted else "done"
        write_json(run.out_dir / layout.RUN, record)
        return record
    finally:
        if spool is not None:  # its disk space back first: a full disk must still take run.json
            spool.close()
