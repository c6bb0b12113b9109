"""Per-frame latency, frames/s and memory against sequence length, ours vs the official code.

  python -m experiments.bench_speed --config tiny --lengths 50 100 200 500 1000 \
      --official /path/to/RetrieveVGGT --official-python /path/to/python-with-torch \
      --out runs/bench_speed_tiny

For each policy (`full` = StreamVGGT, `segment` = RetrieveVGGT) one stream of max(lengths)
frames runs through the jitted scan in chunks, once keeping every frame (capacity = max
length) and once in bounded mode (`--bounded-capacity` slots); the steady-state per-frame
latency at T is the median over the chunks that end in (0.9 T, T] (compile time is
reported apart). With `--official` the official PyTorch code (a checkout the user
provides; never vendored) streams the first `--official-length` frames with the same
weights (built by `experiments/official_runner.py`), and ours streams them keeping every
frame as it does; the ratio of median per-frame latencies over the last fifth of the
frames is reported, plus the max relative output difference as a sanity check. Writes
results.json and latency.png.

With `--whole-process`, whole processes are timed instead, as a user runs them
(`experiments/process_speed.py`).

Configs: the presets of `rvggt_jax.presets` (`tiny` = the fixtures' tiny_config.json,
56x70 frames; `mid`, C 256, 8+8 blocks, 112x154; `full`, StreamVGGT, 392x518) or a JSON path.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from rvggt_jax.config import ATTENTION
from rvggt_jax.resources import host_rss_mib, peak_host_rss_mib

REPO = Path(__file__).resolve().parents[1]


def estimate_flops(cfg, h: int, w: int, history_frames: int) -> float:
    """Multiply-add FLOPs (x2) of one streamed frame: matmuls and attention, heads excluded
    except the camera trunk (the DPT convs are added at the end)."""
    p = cfg.tokens_per_frame(h, w)
    n = (h // cfg.patch_size) * (w // cfg.patch_size)
    c, v = cfg.embed_dim, cfg.vit_dim
    block = lambda t, d: 2 * t * (3 * d * d + d * d + 8 * d * d)  # noqa: E731  qkv, proj, mlp
    f = cfg.vit_depth * (block(n + 5, v) + 4 * (n + 5) ** 2 * v)
    f += cfg.depth * (block(p, c) + 4 * p * p * c)  # frame blocks
    f += cfg.depth * (block(p, c) + 4 * p * p * (history_frames + 1) * c)  # global blocks
    f += 4 * cfg.cam_trunk_depth * block(1, 2 * c)
    fo = cfg.dpt_features
    f += 2 * 2 * sum(oc * 2 * c * n for oc in cfg.dpt_out_channels)  # projections, both heads
    f += 2 * 2 * 9 * fo * fo * (n * 16) * 4  # fusion convs at up to 4x resolution, rough
    return float(f)


def run_ours(
    cfg,
    params: dict,
    frames: np.ndarray,
    policy: str,
    top_k: int,
    anchor: int,
    chunk: int,
    capacity: int,
    dtype: str,
    bounded: bool = False,
    attention: str = "auto",
) -> tuple[list, dict, int | None]:
    """Per-chunk latency [(frames done, seconds per frame)], the outputs and the device peak."""
    import jax

    import rvggt_jax
    from rvggt_jax.driver import Chunking, stream_chunks
    from rvggt_jax.retrieval import RetrievalConfig

    options = rvggt_jax.StreamOptions(
        dtype=dtype,
        retrieval=RetrievalConfig(policy=policy, top_k=top_k, anchor=anchor),
        bounded=bounded,
        attention=attention,
    )
    whole = frames[: len(frames) - len(frames) % chunk]  # whole chunks only: every timing is a full chunk
    per_chunk, outs = [], []
    for r in stream_chunks(
        params,
        whole,
        cfg=cfg,
        options=options,
        capacity=capacity,
        chunking=Chunking(chunk=chunk, keep=("pose_enc", "depth", "world_points"), overlap=False),
    ):
        per_chunk.append((r.first_frame + len(r), r.seconds / len(r)))
        outs.append(r.outputs)
    dev = jax.devices()[0].memory_stats() or {}
    merged = {k: np.concatenate([o[k] for o in outs]) for k in outs[0].kept()}
    return per_chunk, merged, dev.get("peak_bytes_in_use")


def latency_at(per_chunk: list[tuple[int, float]], t: int) -> float:
    window = [s for end, s in per_chunk[1:] if 0.9 * t < end <= t] or [s for end, s in per_chunk[1:] if end <= t][-1:]
    return float(np.median(window)) if window else float("nan")


def run_official(
    args: argparse.Namespace,
    cfg_path: Path,
    weights: Path,
    frames: np.ndarray,
    policy: str,
    top_k: int,
    anchor: int,
    workdir: str,
) -> dict:
    fpath = Path(workdir) / f"frames_{policy}.npz"
    np.savez(fpath, frames=frames.transpose(0, 3, 1, 2))
    out = Path(workdir) / f"official_{policy}.npz"
    cmd = [
        args.official_python,
        str(REPO / "experiments" / "official_runner.py"),
        "run",
        "--checkout",
        args.official,
        "--config",
        str(cfg_path),
        "--weights",
        str(weights),
        "--frames",
        str(fpath),
        "--out",
        str(out),
        "--policy",
        policy,
        "--top-k",
        str(top_k),
        "--anchor",
        str(anchor),
    ]
    subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
    return dict(np.load(out))


def plot(results: dict, path: Path) -> None:
    import cv2

    img = np.full((420, 640, 3), 255, np.uint8)
    series = [(name, r["latency_ms"]) for name, r in results["ours"].items()]
    series += [(f"official {name}", r["latency_ms"]) for name, r in results.get("official", {}).items()]
    xs = sorted({int(t) for _, d in series for t in d})
    ymax = max(v for _, d in series for v in d.values()) * 1.15
    x0, y0, x1, y1 = 60, 360, 620, 30
    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    colours = [
        (200, 60, 30),
        (30, 140, 30),
        (30, 30, 200),
        (160, 40, 160),
        (0, 150, 200),
        (120, 120, 0),
        (90, 90, 90),
        (0, 90, 255),
    ]
    for i, (name, d) in enumerate(series):
        pts = np.array(
            [
                [
                    x0 + (x1 - x0) * np.log(int(t) / xs[0] + 1e-9) / max(np.log(xs[-1] / xs[0]), 1e-9),
                    y0 - (y0 - y1) * v / ymax,
                ]
                for t, v in sorted(d.items(), key=lambda kv: int(kv[0]))
            ],
            np.int32,
        )
        cv2.polylines(img, [pts], False, colours[i % len(colours)], 2)
        for p in pts:
            cv2.circle(img, tuple(int(c) for c in p), 3, colours[i % len(colours)], -1)
        cv2.putText(img, name, (x0 + 10, y1 + 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colours[i % len(colours)], 1)
    cv2.putText(
        img,
        f"ms per frame (0..{ymax:.1f}) vs frames streamed T (log, {xs[0]}..{xs[-1]})",
        (x0, 395),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
    )
    cv2.imwrite(str(path), img)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--size", default=None, help="HxW (default per config)")
    ap.add_argument("--lengths", type=int, nargs="+", default=[50, 100, 200, 500, 1000])
    ap.add_argument("--policies", nargs="+", default=["full", "segment"])
    ap.add_argument("--top-k", type=int, default=47)
    ap.add_argument("--anchor", type=int, default=1)
    ap.add_argument("--chunk", type=int, default=10)
    ap.add_argument("--capacity", type=int, default=None, help="history slots (default: max length, nothing evicted)")
    ap.add_argument(
        "--bounded-capacity", type=int, default=64, help="also run with this many slots in bounded mode (0 = skip)"
    )
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--attention", default="auto", choices=ATTENTION, help="history attention backend")
    ap.add_argument("--official", default=None, help="path of a RetrieveVGGT checkout (optional)")
    ap.add_argument("--official-python", default=sys.executable, help="a Python with torch for the official code")
    ap.add_argument("--official-length", type=int, default=200)
    ap.add_argument(
        "--whole-process",
        action="store_true",
        help="time whole processes instead (experiments/process_speed.py): the official runner, "
        "`experiments.parity stream` and `rvggt reconstruct`, T_long minus T_short of --lengths",
    )
    ap.add_argument("--repeats", type=int, default=3, help="--whole-process: timed repeats (median reported)")
    ap.add_argument("--out", default="runs/bench_speed")
    args = ap.parse_args(argv)
    import jax

    import rvggt_jax
    from rvggt_jax.arguments import exact_size
    from rvggt_jax.attention_choice import machine_fingerprint
    from rvggt_jax.presets import default_size, resolve_config

    cfg = resolve_config(args.config)
    h, w = exact_size(args.size) if args.size else default_size(args.config)
    t_max = max(args.lengths)
    frames = np.random.default_rng(0).uniform(0, 1, (t_max, h, w, 3)).astype(np.float32)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {
        "meta": {
            "config": args.config,
            "image_hw": [h, w],
            "lengths": args.lengths,
            "chunk": args.chunk,
            "dtype": args.dtype,
            "device": str(jax.devices()[0]),
            "cpus": os.cpu_count(),
            "jax": jax.__version__,
            "machine": os.uname().machine,
            **machine_fingerprint(),  # the CPU's name, its ISA, threads, XLA flags, the kernel build
        },
        "ours": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = Path(tmp) / "config.json"
        cfg_path.write_text(json.dumps(cfg.to_dict()))
        if args.official:
            weights = Path(tmp) / "weights.safetensors"
            subprocess.run(
                [
                    args.official_python,
                    str(REPO / "experiments" / "official_runner.py"),
                    "init",
                    "--checkout",
                    args.official,
                    "--config",
                    str(cfg_path),
                    "--weights",
                    str(weights),
                ],
                check=True,
                stderr=subprocess.DEVNULL,
            )
            _, params = rvggt_jax.load(weights, cfg)  # the official random weights, converted
        else:
            params = rvggt_jax.init_params(cfg, jax.random.PRNGKey(0))
        if args.whole_process:
            from experiments import process_speed
            from rvggt_jax.porting.convert import write_converted

            if not args.official:  # the processes read a file: ours, random, in our converted format
                write_converted(Path(tmp) / "weights.safetensors", cfg, params)
            process_speed.main(args, cfg, frames, results["meta"], Path(tmp), out)
            return
        for policy in args.policies:
            runs = {"kept": (args.capacity or t_max, False)}
            if args.bounded_capacity:
                runs["bounded"] = (args.bounded_capacity, True)
            for mode, (capacity, bounded) in runs.items():
                if policy == "full" and bounded and capacity < args.top_k + args.anchor:
                    continue
                per_chunk, outs, peak = run_ours(
                    cfg,
                    params,
                    frames,
                    policy,
                    args.top_k,
                    args.anchor,
                    args.chunk,
                    capacity,
                    args.dtype,
                    bounded,
                    args.attention,
                )
                steady = latency_at(per_chunk, t_max)
                lat = {str(t): 1e3 * latency_at(per_chunk, t) for t in args.lengths}
                history = min(capacity, t_max) - 1 if policy == "full" else min(t_max - 1, args.top_k + args.anchor)
                results["ours"][f"{policy} ({mode}, capacity {capacity})"] = {
                    "latency_ms": lat,
                    "fps": {t: 1e3 / v for t, v in lat.items()},
                    "latency_ratio_max_T_vs_100": (lat[str(t_max)] / lat["100"]) if "100" in lat else None,
                    "first_chunk_s_incl_compile": per_chunk[0][1] * args.chunk,
                    "compile_s_estimate": per_chunk[0][1] * args.chunk - steady * args.chunk,
                    "device_peak_bytes": peak,
                    "host_rss_mib": host_rss_mib(),
                    "flops_per_frame_at_max_T": estimate_flops(cfg, h, w, history),
                }
                print(
                    f"ours {policy} {mode} (capacity {capacity}): "
                    + ", ".join(f"T={t}: {v:.2f} ms" for t, v in lat.items()),
                    flush=True,
                )
            if args.official:
                n = args.official_length
                # Same frames, same weights, and the same memory as the official code: every
                # frame kept (capacity = n).
                per_chunk, outs, _ = run_ours(
                    cfg,
                    params,
                    frames[:n],
                    policy,
                    args.top_k,
                    args.anchor,
                    args.chunk,
                    n,
                    args.dtype,
                    False,
                    args.attention,
                )
                ours_ms = 1e3 * float(np.median([sec for _, sec in per_chunk[1:]][-max(1, n // (5 * args.chunk)) :]))
                off = run_official(args, cfg_path, weights, frames[:n], policy, args.top_k, args.anchor, tmp)
                secs = off["frame_seconds"]
                off_ms = 1e3 * float(np.median(secs[-max(5, n // 5) :]))
                diff = {
                    k: float(np.abs(outs[k] - off[k].reshape(outs[k].shape)).max() / np.abs(off[k]).max())
                    for k in ("pose_enc", "depth", "world_points")
                }
                results.setdefault("official", {})[policy] = {
                    "latency_ms": {
                        str(t): 1e3 * float(np.median(secs[max(5, int(0.9 * t)) : t])) for t in args.lengths if t <= n
                    },
                    "frames": n,
                    "official_ms_last_fifth": off_ms,
                    "ours_ms_last_fifth_capacity_n": ours_ms,
                    "speedup_ours_vs_official": off_ms / ours_ms,
                    "max_rel_output_diff": diff,
                }
                print(
                    f"side by side, {policy}, last fifth of {n} frames: official {off_ms:.2f} ms/frame, "
                    f"ours {ours_ms:.2f} ms/frame -> {off_ms / ours_ms:.1f}x; max rel output diff "
                    + ", ".join(f"{k} {v:.1e}" for k, v in diff.items()),
                    flush=True,
                )
    results["meta"]["max_rss_mib"] = peak_host_rss_mib()
    (out / "results.json").write_text(json.dumps(results, indent=1))
    plot(results, out / "latency.png")
    print(f"wrote {out / 'results.json'} and {out / 'latency.png'}")


if __name__ == "__main__":
    main()
