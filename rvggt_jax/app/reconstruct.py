"""`rvggt reconstruct`: frames in, point cloud, cameras and depth maps out.

One run, top to bottom (`reconstruct`):
  1. `_start`: a resumed state checked against the input, the first frame read, the
     stream's memory checked against the machine;
  2. the attention backend chosen (measured once per machine and shape class);
  3. `_stream`: the chunk driver (`rvggt_jax.driver`) streams the frames, overlapping
     the device with this host work; every finished frame goes to each sink of
     `app.sinks` (points spooled to disk, depth maps, COLMAP images, viewer, Rerun), so
     neither the stream nor the export grows with the input's length;
  4. `scene_files.write_scene`: cameras, trajectory, retrieval, the capped point cloud,
     COLMAP, GLB, preview; then the saved state and run.json.
Every way out of step 3 or 4 finishes run.json (`_record_failure`).
"""

import dataclasses
import itertools
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import jax
import numpy as np

import rvggt_jax
from rvggt_jax import files, output_folder
from rvggt_jax.app import InternalError, UserError, exports, sinks
from rvggt_jax.app.known_cameras import KnownIntrinsics
from rvggt_jax.app.scene_files import Streamed, write_scene
from rvggt_jax.app.state_io import load_state, save_state
from rvggt_jax.config import (
    DEFAULT_CAPACITY,
    DEFAULT_CHUNK,
    DEFAULT_CONF_PERCENTILE,
    DEFAULT_LOOP_GAP,
    DEFAULT_LOOP_Z,
    DEFAULT_MAX_POINTS,
)
from rvggt_jax.driver import stream_chunks
from rvggt_jax.files import make_dirs, write_json
from rvggt_jax.resources import device_memory, host_rss_mib, memory_limit_bytes, peak_host_rss_mib
from rvggt_jax.state import StreamState, init_state
from rvggt_jax.stream import CapacityError, choose_attention, free_slots


@dataclasses.dataclass(frozen=True)
class OutputSettings:
    """Attributes:
    chunk: frames per jitted scan call.
    conf_percentile: per frame, drop the points below this percentile of confidence.
    voxel: voxel size for downsampling the point cloud (0 = off).
    depth_maps: write depth/ (16-bit PNG + confidence .npy per frame).
    max_points: at most this many points in points.ply / scene.glb / COLMAP (a uniform
      random subset of all the kept points, seeded; 0 = no cap, memory then grows with
      the video); the voxel downsampling runs on that subset.
    colmap_images: write each input frame (at the model's size, which the cameras
      describe) into images/, so COLMAP, nerfstudio or gsplat open the model as is.
    points: where the exported world points come from: "pointmap" (the point head) or
      "depth" (the depth head unprojected with the camera; VGGT reports this branch as
      the more accurate one).
    intrinsics: the cameras' known intrinsics (`known_cameras.KnownIntrinsics`: from
      --intrinsics or --intrinsics-file, in input pixels): mapped through the
      preprocessing once per frame, they replace the predicted ones in every export
      (the unprojected points, cameras.json, COLMAP, transforms.json, GLB, viewer, Rerun).
    colmap_text: write the COLMAP model as .txt files instead of COLMAP's binary ones.
    loop_gap, loop_z: the revisits written to loops.json (`app.revisits`): a retrieved
      frame more than loop_gap frames back, loop_z std above the frame's mean relevance.
    """

    chunk: int = DEFAULT_CHUNK
    conf_percentile: float = DEFAULT_CONF_PERCENTILE
    voxel: float = 0.0
    depth_maps: bool = True
    max_points: int = DEFAULT_MAX_POINTS
    colmap_images: bool = True
    points: str = "pointmap"
    intrinsics: KnownIntrinsics | None = None
    colmap_text: bool = False
    loop_gap: int = DEFAULT_LOOP_GAP
    loop_z: float = DEFAULT_LOOP_Z

    @property
    def point_choice(self) -> sinks.PointChoice:
        return sinks.PointChoice(points=self.points, conf_percentile=self.conf_percentile)


@dataclasses.dataclass(frozen=True)
class Run:
    """Everything one run is given (`reconstruct`'s arguments, documented there)."""

    source: Iterable
    cfg: rvggt_jax.ModelConfig
    params: dict
    out_dir: Path
    options: rvggt_jax.StreamOptions
    capacity: int | None
    settings: OutputSettings
    save_state_to: Path | None
    resume_from: Path | None
    settings_record: dict
    log: Callable[[str], None]
    view: object
    rerun_to: Path | str | None
    previous: tuple[Path, ...]
    map_from: Path | None
    localize_map: Path | None


class Progress:
    """One status line on stderr: frames, frames/s, host and device memory."""

    def __init__(self, stream=None):
        stream = stream or sys.stderr  # looked up per run, not bound at import
        self.stream, self.t0 = stream, time.perf_counter()
        self.tty = stream is not None and stream.isatty()

    def update(self, frames: int, steady_fps: float | None, total: int | None = None, extra: str = "") -> None:
        """frames done; steady-state frames/s (None while only the compiled first chunk
        is done); total frames expected (None: unknown, e.g. a stream)."""
        used, _ = device_memory()
        dev = f" | device {used / 2**20:.0f} MiB" if used is not None else ""
        fps = f"{steady_fps:.2f} frames/s" if steady_fps else "compiling..."
        done = f"frames {frames}/{total}" if total else f"frames {frames}"
        eta = f" | ETA {max(total - frames, 0) / steady_fps:.0f} s" if total and steady_fps else ""
        line = f"{done} | {fps}{eta}{extra} | host {host_rss_mib():.0f} MiB{dev}"
        try:  # a closed or full stderr (2>&-, 2>/dev/full) costs the progress line, never the run
            self.stream.write(("\r" + line + "   ") if self.tty else line + "\n")
            self.stream.flush()
        except (AttributeError, OSError, ValueError):
            pass

    def close(self) -> None:
        if self.tty:
            try:
                self.stream.write("\n")
            except (OSError, ValueError):
                pass


def _sampling(source) -> dict:
    """What decides which frames a source yields (a resume must see the same)."""
    return {
        "input": str(Path(source.spec).resolve()) if hasattr(source, "spec") else getattr(source, "name", None),
        "every": getattr(source, "every", 1),
        "fps": getattr(source, "fps", None),
        "width": getattr(source, "width", None),
    }


def _frames_after(frames, skip: int, meta: dict | None):
    """The source's frames from number `skip` on; the frame before must be the one the
    saved state ended with, else the input or its sampling differs from the first run."""
    for frame in frames:
        if frame.index < skip:
            if (
                meta is not None
                and frame.index == skip - 1
                and (frame.source_index != meta["last_source_index"] or frame.name != meta["last_name"])
            ):
                raise UserError(
                    f"the input does not line up with the saved state: its frame {skip - 1} is "
                    f"{frame.name!r}, the state's was {meta['last_name']!r}"
                )
            continue
        yield frame


def reconstruct(
    source: Iterable,
    cfg: rvggt_jax.ModelConfig,
    params: dict,
    out_dir: Path,
    options: rvggt_jax.StreamOptions,
    capacity: int | None,
    settings: OutputSettings = OutputSettings(),
    save_state_to: Path | None = None,
    resume_from: Path | None = None,
    settings_record: dict | None = None,
    log: Callable[[str], None] = print,
    view=None,
    rerun_to: Path | str | None = None,
    previous: Sequence[Path] = (),
    map_from: Path | None = None,
    localize_map: Path | None = None,
) -> dict:
    """Runs the stream over `source` and writes every export into `out_dir`.

    map_from: continue the map saved there from another input (`--map`): this input's
      frames are numbered after the map's, retrieve from its history as from their own,
      and every export is in the map's world frame; a saved state holds both.
    localize_map: localise every frame against the map saved there (`rvggt localize`):
      the map is read, never changed; `options` should be the map's own
      (`state_io.map_options`); no state is saved.

    previous: an earlier run's files in `out_dir` (`--overwrite`): removed only once this
    run has finished its first chunk (until then its run.json lists them, so a run that
    dies first leaves them known to the next --overwrite).

    view: a `rvggt_jax.app.viewer.Scene` to feed each finished frame to (from the host
    side of the chunk driver, so the device never waits for it), or None.
    rerun_to: write a Rerun recording of every finished frame here (`app.rerun_log`), or
      stream it to the Rerun viewer at this address (a str `rerun+http://HOST:PORT/proxy`).

    capacity: history slots of a new stream (None: the most that fit half of the memory
    this process may use, at most DEFAULT_CAPACITY: `_fit_capacity`); with `resume_from`
    it must be None or the saved state's. Returns the run record (also written as
    run.json). A first Ctrl-C (SIGINT) finishes the chunk in flight and stops there:
    everything finished is exported and a saved state holds exactly the exported
    frames. A second one aborts at once: the finished frames are still exported, but no
    state is saved (the one matching them was handed to the aborted chunk).
    """
    run = Run(
        source=source,
        cfg=cfg,
        params=params,
        out_dir=Path(out_dir),
        options=options,
        capacity=capacity,
        settings=settings,
        save_state_to=save_state_to,
        resume_from=resume_from,
        settings_record=settings_record or {},
        log=log,
        view=view,
        rerun_to=rerun_to,
        previous=tuple(Path(p) for p in previous),
        map_from=Path(map_from) if map_from is not None else None,
        localize_map=Path(localize_map) if localize_map is not None else None,
    )
    stop = _StopOnInterrupt(log)  # from the start: a Ctrl-C while loading or compiling is handled too
    recording = None
    ok = False
    try:
        if rerun_to is not None:
            from rvggt_jax.app.rerun_log import RerunLog

            recording = RerunLog(rerun_to)
        record = _run(run, stop, recording)
        ok = True
        return record
    finally:
        if recording is not None:  # closed by _run before its final record; else the partial goes
            recording.close(keep=ok)
        stop.restore()


@dataclasses.dataclass
class _Start:
    """Where the stream starts: the state (None: a new one of `capacity` slots), the
    input's frames already in it (`skip`), the stream number of the input's frame 0
    (`first_number`: after a map's frames), the frames to stream (`first` and the rest)
    and what a saved state must match (`expect`); `saved_backend`: the attention backend
    a resumed state or map was streamed with (None: a new stream, or a state saved
    before states recorded it)."""

    state: StreamState | None
    skip: int
    first_number: int
    frames: Iterable
    image_hw: tuple[int, int]
    capacity: int
    capacity_from: str
    expect: dict
    saved_backend: str | None = None
    chunk: int = DEFAULT_CHUNK


def _start(run: Run) -> _Start:
    """A resumed state checked against this run, the first frame read, and a new
    state's memory checked against the machine's."""
    # The cache dtype spelled out: a float32 stream's state is the same with or without --cache-dtype float32.
    spelled = dataclasses.replace(run.options, cache_dtype=run.options.kv_dtype)
    expect = {"config": run.cfg.to_dict(), "options": repr(spelled), "sampling": _sampling(run.source)}
    states = (run.save_state_to, run.resume_from, run.map_from, run.localize_map)
    if any(path is not None for path in states):  # a state belongs to the weights that made it
        from rvggt_jax.params import fingerprint

        expect["weights"] = fingerprint(run.params)
    state, skip, meta, first_number = None, 0, None, 0
    saved = run.map_from or run.localize_map
    if saved is not None:  # another input's map: its config and weights, and for --map its options
        unchecked = {"sampling"} | ({"options"} if run.localize_map else set())  # localize streams with the map's
        state, meta = load_state(saved, run.cfg, {k: v for k, v in expect.items() if k not in unchecked})
        first_number = int(state.num_frames) if run.map_from else 0
        if run.capacity is not None and run.capacity != state.capacity:
            raise UserError(f"the map has {state.capacity} slots; --capacity {run.capacity} cannot change it")
        run.log(
            f"{'continuing' if run.map_from else 'localising against'} the map {saved} "
            f"({int(state.num_frames)} frames, {state.capacity} slots)"
        )
    elif run.resume_from is not None:
        state, meta = load_state(run.resume_from, run.cfg, {k: v for k, v in expect.items() if k != "sampling"})
        if meta.get("sampling") != expect["sampling"]:
            raise UserError(
                f"{run.resume_from} was saved from another input or sampling "
                f"({meta.get('sampling')} vs {expect['sampling']})"
            )
        if run.capacity is not None and run.capacity != state.capacity:
            raise UserError(
                f"the saved state has {state.capacity} slots; --capacity {run.capacity} cannot change it "
                "(leave --capacity out when resuming)"
            )
        first_number = int(meta.get("first_number", 0))  # a continued map's: its own frames come after
        skip = int(state.num_frames) - first_number
        run.log(f"resuming after {skip} frames from {run.resume_from}")
    frames = _frames_after(iter(run.source), skip, meta)
    first = next(frames, None)
    if first is None:
        raise UserError("no frames to process" + (f" after the {skip} already in the state" if skip else ""))
    image_hw = tuple(first.image.shape[:2])
    if state is not None and image_hw != tuple(state.image_hw):
        h, w = state.image_hw
        raise UserError(
            f"the input's frames are {image_hw[1]}x{image_hw[0]} at this --size; the saved state's are {w}x{h} "
            f"(use --size {w} and an input of the same aspect ratio)"
        )
    _check_known_cameras(run, first)
    if state is not None:
        capacity, how = state.capacity, "the map's" if saved else "the resumed state's"
    else:
        capacity, how = _fit_capacity(run, image_hw)
        run.log(
            f"stream memory: {capacity} history slots at {image_hw[1]}x{image_hw[0]}, cache in {run.options.kv_dtype}, "
            f"{_size(_state_bytes(run, image_hw, capacity))} ({how}; set with --capacity)"
        )
    _check_unbounded_room(run, state, capacity, skip)
    saved_backend = (meta or {}).get("attention")
    chunk = _fit_chunk(run, image_hw, skip)
    return _Start(
        state,
        skip,
        first_number,
        itertools.chain([first], frames),
        image_hw,
        capacity,
        how,
        expect,
        saved_backend,
        chunk,
    )


# Floats a frame holds in a chunk's buffers: its image (3) and its outputs (depth, its
# confidence, the world points (3), theirs).
_CHUNK_FLOATS_PER_PIXEL = 3 + 6


def _fit_chunk(run: Run, image_hw: tuple[int, int], skip: int) -> int:
    """Frames per scan call: --chunk, but for an image list (whose count is exact) at most
    the power of two (from the default chunk up) that holds its frames: a longer chunk
    pads the list with compute for nothing, and inputs of similar lengths share a
    program. Refused where its frame buffers on the device alone (its images and their
    outputs) would take more than the memory here."""
    asked = chunk = run.settings.chunk
    if getattr(run.source, "files", None) is not None:
        frames = run.source.expected_frames - skip
        chunk = min(chunk, max(DEFAULT_CHUNK, 1 << max(frames - 1, 0).bit_length()))
        if chunk < asked:
            run.log(f"chunk: {chunk} frames (--chunk {asked} would pad the {frames} frames with steps for nothing)")
    h, w = image_hw
    nbytes = chunk * h * w * _CHUNK_FLOATS_PER_PIXEL * 4
    limit = memory_limit_bytes()
    if limit is not None and nbytes > limit:
        cut = f" (cut from --chunk {asked} to fit the input)" if chunk < asked else ""
        raise UserError(
            f"a chunk of {chunk} frames{cut} needs {_size(nbytes)} of frame buffers at {w}x{h}, more than the "
            f"{_size(limit)} here; use a smaller --chunk"
        )
    return chunk


def _check_unbounded_room(run: Run, state, capacity: int, skip: int) -> None:
    """An unbounded stream (--no-bound) of an image list too long for its free slots:
    refused before any compute, naming the flags (the chunk driver would refuse it only
    when the slots ran out, after the frames before had streamed). A video's frame count
    is the container's estimate and a live source's unknown: the driver refuses those."""
    expected = getattr(run.source, "expected_frames", None) if getattr(run.source, "files", None) else None
    if run.options.bounded or run.localize_map is not None or expected is None:
        return
    frames = expected - skip
    free = capacity if state is None else free_slots(state)
    if frames <= free:
        return
    if state is None:
        raise UserError(
            f"{frames} frames do not fit an unbounded stream of {capacity} slots (--no-bound): "
            f"use --capacity {frames} or more, or leave out --no-bound"
        )
    raise UserError(
        f"{frames} more frames do not fit: the {'map' if run.map_from else 'saved state'} has {free} free of its "
        f"{capacity} slots and an unbounded stream (--no-bound) drops none"
    )


def _check_known_cameras(run: Run, first) -> None:
    """Given intrinsics cover every frame of a file list and fit the first frame's size:
    checked before any compute (a frame they miss would otherwise fail the run midway)."""
    known = run.settings.intrinsics
    if known is None:
        return
    known.for_frame(first)
    files = getattr(run.source, "files", None)
    every, most = getattr(run.source, "every", 1), getattr(run.source, "max_frames", None)
    if files is not None:
        for index in list(range(0, len(files), every))[:most]:
            known.camera(files[index].name, index)
    elif known.in_order and getattr(run.source, "kind", None) == "video" and run.source.fps is None:
        count = run.source.frame_count  # the container's count: a list per frame must reach its last sampled one
        last = min(count - 1, (most - 1) * every if most else count - 1) // every * every
        if count > 0:
            known.camera(f"{run.source.video.stem}_{last:06d}", last)


def _state_bytes(run: Run, image_hw: tuple[int, int], capacity: int) -> int:
    """Bytes of a new state of `capacity` slots (shapes only: nothing is allocated)."""
    return jax.eval_shape(lambda: init_state(run.cfg, image_hw, capacity, run.options.kv_dtype)).nbytes


def _size(nbytes: float) -> str:
    return f"{nbytes / 2**30:.2f} GiB" if nbytes >= 2**30 else f"{nbytes / 2**20:.1f} MiB"


def _fit_capacity(run: Run, image_hw: tuple[int, int]) -> tuple[int, str]:
    """The new state's slots and how they were chosen ("given" or "fitted"), checked
    against the memory this process may use (`resources.memory_limit_bytes`).

    Given (--capacity): refused if the state alone exceeds that memory (it lives once:
    the chunk driver donates each state to the next call). Not given: the most slots,
    at most DEFAULT_CAPACITY, whose state fits half of it (the other half is the
    network, its activations and the host's buffers), and at least the budget plus one
    (the anchor, the retrieved frames, the frame being written); refused if even that
    does not fit."""
    hw = f"{image_hw[1]}x{image_hw[0]}"
    limit = memory_limit_bytes()
    if run.capacity is not None:
        nbytes = _state_bytes(run, image_hw, run.capacity)
        if limit is not None and nbytes > limit:
            raise UserError(
                f"--capacity {run.capacity} needs {_size(nbytes)} of stream memory at {hw}, more than the "
                f"{_size(limit)} here; use a smaller --capacity or --size, or --cache-dtype int8"
            )
        return run.capacity, "given"
    smallest = run.options.retrieval.budget + 1
    if limit is None:
        return DEFAULT_CAPACITY, "default (the machine's memory is unknown)"
    one, two = _state_bytes(run, image_hw, 1), _state_bytes(run, image_hw, 2)
    per_slot, fixed = two - one, 2 * one - two
    fits = int((limit / 2 - fixed) // per_slot)
    if fits < smallest:
        raise UserError(
            f"the smallest stream ({smallest} slots: the budget of {smallest - 1} frames and the one being written) "
            f"needs {_size(fixed + smallest * per_slot)} at {hw}, more than half of the {_size(limit)} here; "
            "use a smaller --size or --top-k, or --cache-dtype int8"
        )
    return min(DEFAULT_CAPACITY, fits), f"fitted to half of the {_size(limit)} here (at most {DEFAULT_CAPACITY})"


def _choose_backend(run: Run, start: _Start):
    """The attention backend of this run. With --attention auto, a resumed state or a
    map runs the backend it was streamed with (where that backend runs here): backends
    agree only to rounding, so this keeps a resumed or continued stream bit for bit one
    run, whatever a measurement on a busy machine or another run's cached choice says."""
    if run.options.attention == "auto" and start.saved_backend:
        try:  # a name this version lacks, another chip's backend, no compiler here: choose afresh
            saved = dataclasses.replace(run.options, attention=start.saved_backend)
            choice = choose_attention(saved, run.cfg, start.image_hw, start.capacity)
        except ValueError:
            pass
        else:
            return dataclasses.replace(choice, how="saved")
    return choose_attention(run.options, run.cfg, start.image_hw, start.capacity)


def _run(run: Run, stop: "_StopOnInterrupt", recording) -> dict:
    """`reconstruct` with its interrupt handler `stop` installed."""
    out_dir, settings = run.out_dir, run.settings
    make_dirs(out_dir)
    start = _start(run)
    try:  # before anything is written: an explicit backend that cannot run is refused here
        choice = _choose_backend(run, start)
    except ValueError as e:
        raise UserError(str(e)) from None
    options = dataclasses.replace(run.options, attention=choice.backend)
    run.log(f"attention: {choice.backend} ({choice.describe()})")
    # The folders this run makes are recorded before anything goes in them, so a later
    # --overwrite knows them as ours even if this run is killed.
    owned = [name for name in output_folder.RUN_FOLDERS if not (out_dir / name).exists()]
    manifest = output_folder.Manifest(out_dir)  # every file this run commits (run.json's `written`)
    left = {"previous": [p.relative_to(out_dir).as_posix() for p in run.previous]}  # not yet removed
    frame_sinks: list[sinks.Sink] = []
    written = sinks.Written(out_dir)
    if settings.depth_maps:  # before run.json: a folder that cannot be made leaves the previous record
        frame_sinks.append(sinks.DepthSink(written))
    if settings.colmap_images:
        frame_sinks.append(sinks.ColmapImageSink(written))
    running = {"status": "running", "pid": os.getpid(), "owned": owned, "written": [], "journal": manifest.journal}
    write_json(out_dir / "run.json", {**running, **left})
    progress = {"frames": 0}
    try:  # from here every way out finishes run.json
        with files.recording_commits(manifest.committed):
            record = _stream_and_export(
                run, stop, recording, start, choice, options, frame_sinks, manifest, written, left, progress, owned
            )
    except BaseException as error:
        failure, recorded = _record_failure(
            out_dir,
            error,
            owned,
            manifest.names(),
            left["previous"],
            progress["frames"],
            start.first_number + start.skip,
            stop,
        )
        if recorded:  # else the running run.json, naming the journal, is the only list of the files
            _close_journal(manifest)
        raise failure from None
    _close_journal(manifest)  # the final run.json lists every file
    return record


def _close_journal(manifest: output_folder.Manifest) -> None:
    try:
        manifest.close_journal()
    except OSError:
        pass  # a journal left behind is listed nowhere, and harms nothing


def _stream_and_export(
    run, stop, recording, start, choice, options, frame_sinks, manifest, written, left, progress, owned
) -> dict:
    """`_run` from its running run.json on: streams, exports, saves the state and writes
    the final run.json (whose `written` is the manifest's: every file committed)."""
    out_dir, settings = run.out_dir, run.settings
    manifest.open_journal()
    spool = None
    try:
        spool = exports.PointSpool(out_dir)
        frame_sinks.insert(0, sinks.PointSink(spool))
        if run.view is not None:
            frame_sinks.append(sinks.ViewerSink(run.view))
        if recording is not None:
            frame_sinks.append(sinks.RerunSink(recording))
        t_start = time.perf_counter()
        streamed, last = _stream(run, start, options, frame_sinks, stop, manifest, left, progress)
        run.log(f"exporting {len(streamed.names)} frames, {spool.count:,} points kept ...")
        record = write_scene(streamed, spool, settings, written)
        # A second signal swallowed in a callback during the export, found only now: every
        # file is written, so the record says so (interrupted), but no state is saved.
        aborted, stop.aborted = stop.aborted, False
        held = start.first_number + start.skip + len(streamed.names)  # frames the saved state holds
        saved_state = not aborted and _save_state(run, start, last, held, choice.backend)
        close = getattr(run.source, "close", None)  # a source holding a camera or a connection (live)
        if close is not None:  # closed before its counts are read: a run stopped early leaves a frame pending
            close()
        _, peak_dev = device_memory()
        record.update(
            {
                "interrupted": last.interrupted or aborted,
                "interrupted_after_frame": streamed.numbers[-1] if last.interrupted or aborted else None,
                "signal": stop.signal_name if stop.signum else None,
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
                "versions": {
                    "rvggt_jax": rvggt_jax.__version__,
                    "jax": jax.__version__,
                    "python": platform.python_version(),
                },
                "device": str(jax.local_devices()[0]),
                "timings": {"total_s": time.perf_counter() - t_start, **last.timings},
                "peak_memory": {
                    "host_rss_mib": peak_host_rss_mib(),
                    "device_peak_mib": peak_dev / 2**20 if peak_dev is not None else None,
                },
                "state_saved_to": str(run.save_state_to) if saved_state else None,
                "frames_expected": getattr(run.source, "expected_frames", None),
                "frames_decoded": getattr(run.source, "frames_decoded", None),
                "live": _live_record(run.source, last),
                "map": _map_record(run, start),
            }
        )
        record["rerun_recording"] = str(run.rerun_to) if run.rerun_to is not None else None
        if recording is not None:  # finished under its name before the record says so
            recording.close(keep=True)
        record["written"] = sorted({*manifest.names(), "run.json"})
        record["owned"] = owned
        record["status"] = "interrupted" if last.interrupted or aborted else "done"
        write_json(out_dir / "run.json", record)
        return record
    finally:
        if spool is not None:  # its disk space back first: a full disk must still take run.json
            spool.close()


@dataclasses.dataclass
class _Last:
    """How the stream ended: the last frame and the state after it, whether a signal
    stopped it, the timings and the live latencies (s, per frame: after the first chunk,
    and the first chunk's, which include the compile)."""

    frame: object
    state: StreamState
    interrupted: bool
    timings: dict
    latencies: list[float]
    first_latencies: list[float]
    counts_after_first: tuple[int, int] | None


def _stream(run, start, options, frame_sinks, stop, manifest, left, progress) -> tuple[Streamed, _Last]:
    """Streams every frame through the chunk driver and each finished frame through the
    sinks; the earlier run's files go once the first chunk's are written."""
    numbers, names, pose_enc, selected, scores, cameras, spreads = [], [], [], [], [], [], []
    timings = {"first_chunk_s_incl_compile": None, "steady_frames_per_s": None}
    steady_s, steady_frames = 0.0, 0
    latencies: list[float] = []  # live, per frame after the first chunk (whose include the compile)
    first_latencies: list[float] = []
    counts_after_first = None  # live: (received, dropped) when the first chunk was done
    last_frame, last_state = None, start.state
    bar = Progress()
    total = getattr(run.source, "expected_frames", None)
    chunks = stream_chunks(
        run.params,
        start.frames,
        cfg=run.cfg,
        options=options,
        state=start.state,
        capacity=start.capacity,
        chunk=start.chunk,
        image_of=lambda f: f.image,
        stop=stop,
        # A live frame's outputs go out as soon as they are done: overlapping would hold them
        # until the camera's next frame has arrived and been dispatched (a frame time more).
        overlap=getattr(run.source, "kind", None) != "live",
        localize=run.localize_map is not None,
    )
    aborted = False
    try:
        for result in chunks:
            out = result.outputs
            first_chunk = timings["first_chunk_s_incl_compile"] is None
            if first_chunk:
                timings["first_chunk_s_incl_compile"] = result.seconds
            else:
                steady_s, steady_frames = steady_s + result.seconds, steady_frames + len(result)
            chunk_cams = sinks.chunk_cameras(out["pose_enc"], result.items, run.settings.intrinsics)
            for j, frame in enumerate(result.items):
                points, colors, pixels = sinks.kept_points(out, j, frame, chunk_cams, run.settings.point_choice)
                finished = sinks.FinishedFrame(
                    number=start.first_number + frame.index,  # the input's frame 0 follows a map's frames
                    source=frame,
                    depth=out["depth"][j, ..., 0],
                    depth_conf=out["depth_conf"][j],
                    w2c=chunk_cams.w2c[j],
                    c2w=chunk_cams.c2w[j],
                    k=chunk_cams.k[j],
                    points=points,
                    colors=colors,
                    pixels=pixels,
                )
                progress["frames"] += 1  # streamed, whether or not its files can be written
                for sink in frame_sinks:
                    sink.add(finished)
                if frame.arrived is not None:  # live: from its arrival to its outputs in every sink
                    (first_latencies if first_chunk else latencies).append(time.perf_counter() - frame.arrived)
                numbers.append(finished.number)
                names.append(frame.name)
            pose_enc.append(out["pose_enc"])
            selected.append(out["selected"])
            scores.append(out["selected_scores"])
            spreads.append(np.stack([out["score_mean"], out["score_std"]], axis=1))
            cameras.append(chunk_cams)
            if first_chunk:  # the new run works and its first files are written: the old one's go
                kept = {"colmap"} | ({"depth"} if run.settings.depth_maps else set())
                kept |= {"colmap/sparse", "colmap/sparse/0", "sparse", "sparse/0"}
                kept |= {"images"} if run.settings.colmap_images else set()
                output_folder.remove_previous(run.out_dir, list(run.previous), kept, left, manifest.names())
            last_frame, last_state = result.items[-1], result.state
            timings["steady_frames_per_s"] = steady_frames / steady_s if steady_s else None
            live = ""
            if result.items[-1].arrived is not None:
                if first_chunk:
                    counts_after_first = (run.source.received, run.source.dropped)
                newest = (latencies or first_latencies)[-1]
                live = f" | latency {1e3 * newest:.0f} ms | dropped {run.source.dropped}/{run.source.received}"
            bar.update(len(names) + start.skip, timings["steady_frames_per_s"], total, live)
            stop.check()  # a second signal swallowed where it landed: abort here, between chunks
        stop.check()
    except KeyboardInterrupt:
        aborted = True
        stop.aborted = False  # handled here: the export goes on (one more signal aborts it)
        whole = sum(len(p) for p in pose_enc)  # an abort inside a chunk's frames: export whole chunks only
        del numbers[whole:], names[whole:]
        for sink in frame_sinks:  # the cut chunk's points are not in the cloud either
            if hasattr(sink, "keep_first"):
                sink.keep_first(whole)
        run.log("\naborted: exporting the frames finished so far (no state is saved)")
    finally:
        bar.close()
    interrupted = aborted or stop.requested
    stop.exporting = True  # from here on a first Ctrl-C only says the export goes on
    if stop.requested and not aborted and names:
        run.log(f"stopped after frame {numbers[-1]}: exporting")
    if not names:
        if interrupted:  # stopped before any frame finished: nothing to export
            raise KeyboardInterrupt
        raise UserError("no frames were finished")
    streamed = Streamed(
        numbers=numbers,
        names=names,
        image_hw=start.image_hw,
        pose_enc=np.concatenate(pose_enc),
        cameras=sinks.Cameras.concatenate(cameras),
        selected=np.concatenate(selected),
        scores=np.concatenate(scores),
        score_spread=np.concatenate(spreads),
        revisits=run.localize_map is None,
    )
    return streamed, _Last(last_frame, last_state, interrupted, timings, latencies, first_latencies, counts_after_first)


def _save_state(run: Run, start: _Start, last: _Last, frames: int, backend: str) -> bool:
    """--save-state: the state after the last exported frame, unless an abort handed it
    to a chunk that never finished (then its buffers are gone and nothing is saved).
    `frames`: how many the state holds (the saved state's and this run's); `backend`:
    the attention backend that streamed them (a resume's "auto" runs it again)."""
    if run.save_state_to is None or any(a.is_deleted() for a in jax.tree.leaves(last.state)):
        return False
    options = dataclasses.replace(run.options, attention="auto")  # what is computed; how is each run's own
    save_state(
        run.save_state_to,
        last.state,
        {
            **start.expect,
            "image_hw": list(start.image_hw),
            "capacity": last.state.capacity,
            "kv_dtype": str(last.state.k.dtype),
            "frames": frames,
            "first_number": start.first_number,
            "stream_options": options.to_dict(),  # what `rvggt localize` streams with
            "attention": backend,
            "last_source_index": last.frame.source_index,
            "last_name": last.frame.name,
        },
    )
    return True


def _map_record(run: Run, start: _Start) -> dict | None:
    """What a run did with a saved map (None: it made its own)."""
    if run.localize_map is not None:
        return {"localized_against": str(run.localize_map), "map_frames": int(start.state.num_frames), "changed": False}
    if run.map_from is not None:
        return {"continued": str(run.map_from), "map_frames": start.first_number}
    return None


def _live_record(source, last: "_Last") -> dict | None:
    """A live source's counts and its latencies, arrival to outputs: median and p95 of the
    steady frames (after the first chunk; the first chunk's, compile included, apart)."""
    if not hasattr(source, "dropped"):
        return None
    steady = last.latencies or last.first_latencies  # a run of one chunk has only those
    return {
        "received": source.received,
        "dropped": source.dropped,
        "drop_rate": source.dropped / source.received if source.received else None,
        "steady_drop_rate": _steady_drop_rate(source, last.counts_after_first),
        "median_latency_s": float(np.median(steady)) if steady else None,
        "p95_latency_s": float(np.percentile(steady, 95)) if steady else None,
        "latency_frames": len(steady),
        "latency_of": "steady frames" if last.latencies else "the first chunk (compile included): no other",
        "first_chunk_latency_s": float(max(last.first_latencies)) if last.first_latencies else None,
    }


def _steady_drop_rate(source, counts_after_first) -> float | None:
    """Frames dropped / received after the first chunk (the compile drops every frame it outlasts)."""
    if counts_after_first is None:
        return None
    received, dropped = source.received - counts_after_first[0], source.dropped - counts_after_first[1]
    return dropped / received if received > 0 else None


def _record_failure(out_dir, error, owned, written, previous, frames, skip, stop) -> tuple[BaseException, bool]:
    """run.json of a run that did not finish, and (the error to raise, whether run.json was
    written): a signal's abort as it is; the user's input or the machine (OSError: a full
    disk, a vanished folder) as one UserError line; anything else, a bug of ours, as one
    InternalError line."""
    import errno
    import traceback

    if isinstance(error, KeyboardInterrupt):
        status, reason, raised = "interrupted", f"aborted by a second {stop.signal_name}", error
    elif isinstance(error, UserError | CapacityError):
        status, reason, raised = "failed", str(error), error
    elif isinstance(error, OSError):
        where = f" writing {error.filename}" if error.filename else ""
        if error.errno == errno.ENOSPC:  # the device of the file it was writing, where known
            folder = Path(error.filename).parent if error.filename else out_dir
            reason = f"no space left on the device of {folder}{where}"
        else:
            reason = f"{error.strerror or error}{where}"
        status, raised = "failed", UserError(reason)
    else:
        reason = f"internal error ({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})"
        status, raised = "failed", InternalError(f"{reason}; a bug of rvggt: please report it with {out_dir}/run.json")
    record = {
        "status": status,
        "interrupted": status == "interrupted",
        "reason": reason,
        "frames": 0,  # none exported as a whole (cameras, points): the depth maps streamed are in `written`
        "frames_streamed": frames,
        "first_frame": skip,
        "signal": stop.signal_name if stop.signum else None,
        "owned": owned,
        "written": sorted({*written, "run.json"}),
        "previous": previous,
    }
    if isinstance(raised, InternalError):
        record["traceback"] = traceback.format_exception(error)
    try:
        write_json(out_dir / "run.json", record)
    except OSError:
        return raised, False  # a full disk may not take even this: the one-line error still says why
    return raised, True


class _StopOnInterrupt:
    """Every signal that asks a process to end (`SIGNALS`: Ctrl-C; SIGTERM from SLURM,
    `timeout`, `docker stop` and systemd; SIGHUP, a closed terminal; SIGQUIT, Ctrl-\\;
    SIGUSR1/SIGUSR2, which SLURM's `--signal` sends ahead of a time limit; SIGXCPU, a
    batch scheduler's CPU limit) ends the run the same clean way. The first asks the
    chunk driver to stop after the chunk in flight (called as the driver's `stop`); a
    second raises KeyboardInterrupt (the stream stops at once and its whole chunks are
    exported; one more aborts the export). `signum` is the first one (the exit code is
    128 + it). Installed only in the main thread (signal handlers cannot be set elsewhere)."""

    SIGNALS = tuple(
        getattr(signal, name)
        for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGXCPU")
        if hasattr(signal, name)
    )

    def __init__(self, log: Callable[[str], None]):
        self.requested = False  # asked while frames were still streaming
        self.exporting = False
        self.aborted = False  # a second signal came (its KeyboardInterrupt may have been swallowed)
        self.signum: int | None = None
        self._asked_during_export = False
        self._log = log
        self._previous = {}
        self._unraisable = None
        if threading.current_thread() is threading.main_thread():
            # A signal the caller ignores stays ignored: `nohup` (SIGHUP), a script's
            # background job (SIGINT) must not stop the run.
            taken = [s for s in self.SIGNALS if signal.getsignal(s) is not signal.SIG_IGN]
            self._previous = {s: signal.signal(s, self._handle) for s in taken}
            # A signal that lands in a garbage-collection or __del__ callback has its
            # KeyboardInterrupt swallowed there ("Exception ignored in ...", a traceback on
            # stderr): say nothing, and `check` raises it again at the next safe point.
            self._unraisable = sys.unraisablehook
            sys.unraisablehook = self._swallowed

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum or signal.SIGINT).name

    def _handle(self, signum, frame):
        again = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        if self.signum is not None and signum == getattr(signal, "SIGXCPU", None):
            return  # the kernel sends it every second past the soft CPU limit: it asks once, never aborts
        if self.signum is None:
            self.signum = signum
        if self.requested or self._asked_during_export:
            self.aborted = True
            raise self._abort()
        if self.exporting:
            self._asked_during_export = True
            self._log(f"\n{self.signal_name}: the frames are all done; finishing the export ({again} again to abort)")
            return
        self.requested = True
        self._log(f"\n{self.signal_name}: finishing the chunk in flight, then exporting ({again} again to abort)")

    def _abort(self) -> KeyboardInterrupt:
        aborted = KeyboardInterrupt()
        aborted.signum = self.signum  # the exit code is 128 + the first signal's number
        return aborted

    def _swallowed(self, unraisable) -> None:
        if not (self.aborted and isinstance(unraisable.exc_value, KeyboardInterrupt)):
            (self._unraisable or sys.__unraisablehook__)(unraisable)

    def check(self) -> None:
        """Raises the abort a second signal asked for, if it was swallowed where it landed."""
        if self.aborted:
            raise self._abort()

    def __call__(self) -> bool:
        self.check()
        return self.requested

    def restore(self) -> None:
        for s, previous in self._previous.items():
            signal.signal(s, previous)
        self._previous = {}
        if self._unraisable is not None:
            sys.unraisablehook, self._unraisable = self._unraisable, None
