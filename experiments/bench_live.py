"""Live latency: `rvggt reconstruct` on a loopback MJPEG camera, per chunk length.

A camera (`rvggt_jax.testing.MJPEGServer`, 320x240 JPEG frames on 127.0.0.1) sends at
--fps; each cell streams it through the tool's own pipeline (`LiveSource` and
`app.reconstruct.reconstruct`, the path of `rvggt reconstruct URL`, default options, random
weights of a preset at its default width) until --frames frames are exported, and reads the
run's record: latency from a frame's arrival to its outputs in every sink (median and p95 of
the frames after the first chunk, whose include the compile), steady frames/s, the drop rate
after the first chunk, and the latency in steady frame times (median latency x frames/s).
With --view the live viewer is fed too, and the time it takes to show each frame
(`Scene.add_frame`) is reported against the frame time.

    python -m experiments.bench_live --configs tiny mid --fps 15 30 --chunks 1 2 4 8 --out runs/bench_live
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _viewer_timed():
    """A live viewer on a free port whose add_frame durations (s) are kept."""
    import socket

    from rvggt_jax.app import viewer

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    scene, durations = viewer.Scene([], port=port), []
    add = scene.add_frame

    def timed(frame, redraw=True):
        t = time.perf_counter()
        add(frame, redraw)
        durations.append(time.perf_counter() - t)

    scene.add_frame = timed
    return scene, durations


def run_cell(cfg, params, width, fps, chunk, frames, out_dir, view) -> dict:
    from rvggt_jax.app.frames import LiveSource
    from rvggt_jax.app.reconstruct import OutputSettings, Run, reconstruct
    from rvggt_jax.config import StreamOptions
    from rvggt_jax.testing import MJPEGServer, texture_jpegs

    scene, shown = _viewer_timed() if view else (None, [])
    try:
        with MJPEGServer(texture_jpegs(60, (320, 240)), fps=fps) as camera:
            source = LiveSource(camera.url, target_width=width, max_frames=frames)
            run = Run(
                source,
                cfg,
                params,
                out_dir,
                StreamOptions(),
                None,
                OutputSettings(chunk=chunk),
                view=scene,
                log=lambda m: None,
            )
            record = reconstruct(run)
            connections = camera.connections
    finally:
        if scene is not None:
            scene.close()
    live, timings = record["live"], record["timings"]
    fps_out = timings["steady_frames_per_s"]
    cell = {
        "camera_fps": fps,
        "chunk": chunk,
        "frames": record["frames"],
        "steady_frames_per_s": fps_out,
        "median_latency_ms": 1e3 * live["median_latency_s"],
        "p95_latency_ms": 1e3 * live["p95_latency_s"],
        "latency_in_frame_times": live["median_latency_s"] * fps_out if fps_out else None,
        "steady_drop_rate": live["steady_drop_rate"],
        "drop_rate": live["drop_rate"],
        "first_chunk_latency_s": live["first_chunk_latency_s"],
        "connections": connections,
        "capacity": record["stream"]["capacity"],
        "attention": record["stream"]["attention"],
    }
    if view and shown:
        steady = shown[chunk:] or shown
        cell["view_median_ms"] = 1e3 * float(np.median(steady))
        cell["view_p95_ms"] = 1e3 * float(np.percentile(steady, 95))
    return cell


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["tiny", "mid"])
    ap.add_argument("--fps", type=float, nargs="+", default=[15.0, 30.0])
    ap.add_argument("--chunks", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--frames", type=int, default=64, help="frames exported per cell (default 64)")
    ap.add_argument("--view", action="store_true", help="feed the live viewer too and time it")
    ap.add_argument("--out", default="runs/bench_live")
    args = ap.parse_args(argv)
    import jax

    from rvggt_jax.attention_choice import machine_fingerprint
    from rvggt_jax.params import init_params
    from rvggt_jax.presets import PRESETS

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = {**machine_fingerprint(), "jax": jax.__version__, "device": str(jax.devices()[0])}
    results = {"machine": machine, "cells": []}
    for name in args.configs:
        cfg, (_, width) = PRESETS[name]
        params = init_params(cfg, jax.random.PRNGKey(0))
        for fps in args.fps:
            for chunk in args.chunks:
                cell = run_cell(cfg, params, width, fps, chunk, args.frames, out / f"{name}_{fps:g}_{chunk}", args.view)
                cell = {"config": name, "width": width, **cell}
                results["cells"].append(cell)
                print(json.dumps(cell), flush=True)
    (out / "bench_live.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
