"""Memory against frames streamed: host RSS, device memory and state bytes.

  python -m experiments.bench_memory --frames 10000 --capacity 32 --out runs/bench_memory

Streams synthetic frames through a random-weight model (--config: a preset or JSON,
default the "small" preset) in
fixed-size chunks (one compile per chunk shape) for three settings: `full`
(StreamVGGT, capacity = all frames up to --full-frames), `segment` with a fixed
capacity and no bound (it must stop at the capacity), and `segment` bounded (any
length). Writes results.json and memory.png (drawn with OpenCV).
"""

import argparse
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from rvggt_jax.files import atomic_write
from rvggt_jax.resources import device_memory, host_rss_mib, peak_host_rss_mib


def _device_mib() -> float:
    used, _ = device_memory()
    return used / 2**20 if used is not None else float("nan")


def run_setting(
    name: str, cfg, params: dict, options, capacity: int, total: int, chunk: int, h: int, w: int
) -> list[dict]:
    import itertools

    from rvggt_jax.driver import Chunking, stream_chunks
    from rvggt_jax.testing import random_frames

    rows, t0 = [], time.perf_counter()
    frames = random_frames(chunk, h, w, seed=1)
    video = itertools.islice(itertools.cycle(frames), total)  # a lazy stream of `total` frames
    for r in stream_chunks(
        params, video, cfg=cfg, options=options, capacity=capacity, chunking=Chunking(chunk=chunk, keep=("depth",))
    ):
        state_bytes = r.state.nbytes
        rows.append(
            {
                "frames": r.first_frame + len(r),
                "rss_mib": host_rss_mib(),
                "device_mib": _device_mib(),
                "state_bytes": state_bytes,
                "seconds": time.perf_counter() - t0,
            }
        )
    done = rows[-1]["frames"]
    print(
        f"{name}: {done} frames, state {state_bytes / 2**20:.2f} MiB, RSS {rows[0]['rss_mib']:.0f} -> "
        f"{rows[-1]['rss_mib']:.0f} MiB, {rows[-1]['seconds']:.1f} s"
    )
    return rows


def plot(results: dict, path: Path) -> None:
    import cv2

    img = np.full((420, 640, 3), 255, np.uint8)
    colours = [(200, 60, 30), (30, 140, 30), (30, 30, 200)]
    xmax = max(r["frames"] for rows in results.values() for r in rows)
    ymax = max(r["rss_mib"] for rows in results.values() for r in rows) * 1.1
    x0, y0, x1, y1 = 60, 360, 620, 30
    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    for i, (name, rows) in enumerate(results.items()):
        pts = np.array(
            [[x0 + (x1 - x0) * r["frames"] / xmax, y0 - (y0 - y1) * r["rss_mib"] / ymax] for r in rows], np.int32
        )
        cv2.polylines(img, [pts], False, colours[i % 3], 2)
        cv2.putText(img, name, (x0 + 10, y1 + 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colours[i % 3], 1)
    cv2.putText(
        img,
        f"host RSS (MiB, 0..{ymax:.0f}) vs frames (0..{xmax})",
        (x0, 395),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 0, 0),
        1,
    )
    atomic_write(path, cv2.imencode(".png", img)[1].tobytes())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--capacity", type=int, default=32)
    ap.add_argument("--full-frames", type=int, default=500, help="length of the full-cache run")
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--out", default="runs/bench_memory")
    ap.add_argument("--config", default="small", help="model config: a preset (rvggt_jax.presets) or JSON")
    ap.add_argument("--size", default="28x42", help="frame HxW, multiples of 14")
    args = ap.parse_args(argv)
    import rvggt_jax
    from rvggt_jax.arguments import exact_size
    from rvggt_jax.presets import resolve_config
    from rvggt_jax.retrieval import RetrievalConfig

    cfg = resolve_config(args.config)
    params = rvggt_jax.init_params(cfg, jax.random.PRNGKey(0))
    h, w = exact_size(args.size)
    seg = RetrievalConfig(policy="segment", top_k=args.capacity - 2, anchor=1)
    results = {
        "full (StreamVGGT)": run_setting(
            "full",
            cfg,
            params,
            rvggt_jax.StreamOptions(retrieval=RetrievalConfig(policy="full")),
            args.full_frames,
            args.full_frames,
            args.chunk,
            h,
            w,
        ),
        f"segment, capacity {args.capacity}, unbounded": run_setting(
            "segment",
            cfg,
            params,
            rvggt_jax.StreamOptions(retrieval=seg),
            args.capacity,
            args.capacity // args.chunk * args.chunk or args.capacity,
            min(args.chunk, args.capacity),
            h,
            w,
        ),
        f"segment, capacity {args.capacity}, bounded": run_setting(
            "segment-bounded",
            cfg,
            params,
            rvggt_jax.StreamOptions(retrieval=seg, bounded=True),
            args.capacity,
            args.frames,
            args.chunk,
            h,
            w,
        ),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": os.uname().machine,
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "image": [h, w],
        "config": args.config,
        "max_rss_mib": peak_host_rss_mib(),
    }
    (out / "results.json").write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    plot(results, out / "memory.png")
    print(f"wrote {out / 'results.json'} and {out / 'memory.png'}")


if __name__ == "__main__":
    main()
