"""The stream loop of a run: frames through the chunk driver, finished frames to the sinks.

`StreamLoop.run` streams every frame through `rvggt_jax.driver.stream_chunks` (which
overlaps the device with this host work) and hands each finished frame to every sink of
`app.sinks`; it returns what it gathered (`Streamed`, for the scene files) and how the
stream ended (`Last`). What it counts is its own (`frames_streamed`), read by the caller
when the loop fails.
"""

import dataclasses
import sys
import time

import numpy as np

from rvggt_jax import output_folder
from rvggt_jax import output_layout as layout
from rvggt_jax.app import UserError, sinks
from rvggt_jax.app.interrupts import StopOnInterrupt
from rvggt_jax.app.resume import Start
from rvggt_jax.app.run_spec import Run
from rvggt_jax.app.scene_files import Streamed
from rvggt_jax.config import StreamOptions
from rvggt_jax.driver import Chunking, stream_chunks
from rvggt_jax.resources import device_memory, host_rss_mib
from rvggt_jax.state import StreamState
from rvggt_jax.stream import FrameOutputs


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


@dataclasses.dataclass
class Last:
    """How the stream ended.

    frame, state: the last exported frame and the state after it.
    interrupted: a signal stopped the stream.
    timings: the first chunk's seconds (compile included) and the steady frames/s.
    latencies, first_latencies: a live source's seconds from a frame's arrival to its
      outputs in every sink, after the first chunk and in it (compile included).
    counts_after_first: a live source's (received, dropped) once the first chunk was done.
    """

    frame: object
    state: StreamState
    interrupted: bool
    timings: dict
    latencies: list[float]
    first_latencies: list[float]
    counts_after_first: tuple[int, int] | None


class StreamLoop:
    """One run's stream: `run()` once. `frames_streamed` counts the frames that came out
    of the network, whether or not their files could be written."""

    def __init__(
        self,
        run: Run,
        start: Start,
        options: StreamOptions,
        frame_sinks: list[sinks.Sink],
        stop: StopOnInterrupt,
        previous: output_folder.PreviousRun,
        manifest: output_folder.Manifest,
    ):
        self.run_, self.start, self.options, self.sinks = run, start, options, frame_sinks
        self.stop, self.previous, self.manifest = stop, previous, manifest
        self.frames_streamed = 0
        self.numbers: list[int] = []
        self.names: list[str] = []
        self.chunks: list[dict] = []  # per chunk: pose_enc, selected, scores, score_spread
        self.cameras: list[sinks.Cameras] = []
        self.timings = {"first_chunk_s_incl_compile": None, "steady_frames_per_s": None}
        self.steady_s, self.steady_frames = 0.0, 0
        self.latencies: list[float] = []
        self.first_latencies: list[float] = []
        self.counts_after_first: tuple[int, int] | None = None
        self.last_frame, self.last_state = None, start.state

    def run(self) -> tuple[Streamed, Last]:
        """Streams every frame; a first signal ends it after the chunk in flight, a second
        at once (whole chunks only are kept). Returns what the scene files need."""
        run, bar, aborted = self.run_, Progress(), False
        try:
            for result in self._driver():
                self._take_chunk(result)
                bar.update(
                    len(self.names) + self.start.skip,
                    self.timings["steady_frames_per_s"],
                    run.source.expected_frames,
                    self._live_text(result),
                )
                self.stop.check()  # a second signal swallowed where it landed: abort here, between chunks
            self.stop.check()
        except KeyboardInterrupt:
            aborted = True
            self.stop.aborted = False  # handled here: the export goes on (one more signal aborts it)
            self._keep_whole_chunks()
            run.log("\naborted: exporting the frames finished so far (no state is saved)")
        finally:
            bar.close()
        interrupted = aborted or self.stop.requested
        self.stop.exporting = True  # from here on a first Ctrl-C only says the export goes on
        if self.stop.requested and not aborted and self.names:
            run.log(f"stopped after frame {self.numbers[-1]}: exporting")
        if not self.names:
            if interrupted:  # stopped before any frame finished: nothing to export
                raise KeyboardInterrupt
            raise UserError("no frames were finished")
        last = Last(
            self.last_frame,
            self.last_state,
            interrupted,
            self.timings,
            self.latencies,
            self.first_latencies,
            self.counts_after_first,
        )
        return self._streamed(), last

    def _driver(self):
        run, start = self.run_, self.start
        return stream_chunks(
            run.params,
            start.frames,
            cfg=run.cfg,
            options=self.options,
            state=start.state,
            capacity=start.capacity,
            localize=run.localize_map is not None,
            # A live frame's outputs go out as soon as they are done: overlapping would hold them
            # until the camera's next frame has arrived and been dispatched (a frame time more).
            chunking=Chunking(
                chunk=start.chunk, image_of=lambda f: f.image, stop=self.stop, overlap=run.source.kind != "live"
            ),
        )

    def _take_chunk(self, result) -> None:
        """A finished chunk: each frame to every sink, its records kept, and after the
        first chunk the earlier run's files removed (the new run works)."""
        out, first_chunk = result.outputs, self.timings["first_chunk_s_incl_compile"] is None
        if first_chunk:
            self.timings["first_chunk_s_incl_compile"] = result.seconds
        else:
            self.steady_s, self.steady_frames = self.steady_s + result.seconds, self.steady_frames + len(result)
        chunk_cams = sinks.chunk_cameras(out["pose_enc"], result.items, self.run_.settings.intrinsics)
        for j, frame in enumerate(result.items):
            self._take_frame(out, j, frame, chunk_cams, first_chunk)
        self.chunks.append(
            {
                "pose_enc": out["pose_enc"],
                "selected": out["selected"],
                "scores": out["selected_scores"],
                "score_spread": np.stack([out["score_mean"], out["score_std"]], axis=1),
            }
        )
        self.cameras.append(chunk_cams)
        if first_chunk:
            settings = self.run_.settings
            kept = set(layout.WRITTEN_FOLDERS) | ({layout.DEPTH} if settings.depth_maps else set())
            kept |= {layout.IMAGES} if settings.colmap_images else set()
            self.previous.remove(kept, self.manifest.names())
            if result.items[-1].arrived is not None:
                self.counts_after_first = self.run_.source.live_counts()
        self.last_frame, self.last_state = result.items[-1], result.state
        self.timings["steady_frames_per_s"] = self.steady_frames / self.steady_s if self.steady_s else None

    def _take_frame(self, out: FrameOutputs, j: int, frame, chunk_cams: sinks.Cameras, first_chunk: bool) -> None:
        points, colors, pixels = sinks.kept_points(out, j, frame, chunk_cams, self.run_.settings.point_choice)
        finished = sinks.FinishedFrame(
            number=self.start.first_number + frame.index,  # the input's frame 0 follows a map's frames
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
        self.frames_streamed += 1  # streamed, whether or not its files can be written
        for sink in self.sinks:
            sink.add(finished)
        if frame.arrived is not None:  # live: from its arrival to its outputs in every sink
            (self.first_latencies if first_chunk else self.latencies).append(time.perf_counter() - frame.arrived)
        self.numbers.append(finished.number)
        self.names.append(frame.name)

    def _live_text(self, result) -> str:
        if result.items[-1].arrived is None:
            return ""
        received, dropped = self.run_.source.live_counts()
        newest = (self.latencies or self.first_latencies)[-1]
        return f" | latency {1e3 * newest:.0f} ms | dropped {dropped}/{received}"

    def _keep_whole_chunks(self) -> None:
        """An abort inside a chunk's frames: only whole chunks are exported, so the cut
        chunk's frames and points go."""
        whole = sum(len(c["pose_enc"]) for c in self.chunks)
        del self.numbers[whole:], self.names[whole:]
        for sink in self.sinks:
            if hasattr(sink, "keep_first"):
                sink.keep_first(whole)

    def _streamed(self) -> Streamed:
        joined = lambda key: np.concatenate([c[key] for c in self.chunks])  # noqa: E731
        return Streamed(
            numbers=self.numbers,
            names=self.names,
            image_hw=self.start.image_hw,
            pose_enc=joined("pose_enc"),
            cameras=sinks.Cameras.concatenate(self.cameras),
            selected=joined("selected"),
            scores=joined("scores"),
            score_spread=joined("score_spread"),
            revisits=self.run_.localize_map is None,
        )
