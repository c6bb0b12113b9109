"""The full 1.2B architecture against the official code at steady state, side by side.

  python -m experiments.full_side_by_side --official /path/to/RetrieveVGGT \
      --official-python /path/to/python-with-torch --history 48 --frames 3 --out runs/full_side_by_side

Streaming the 50-odd frames that fill a budget of 48 costs the 1.2B model an hour a side on
a 2-core CPU, so both sides start from caches that already hold `--history` frames:
  - ours: a state whose first `history` slots are live (K/V zeros: the arithmetic costs
    the same whatever the values; random key descriptors), policy segment
    with budget 1 + (history - 1): every frame selects `history` of the frames it has;
  - official: the official `inference()` loop from the caches of one real frame repeated
    to `history` frames (`official_runner.py steady`): StreamVGGT's path, every cached
    frame attended, the same attention size. (Its retrieval path gathers the selected
    frames on top of this, so the official time here is, if anything, low.)
Each side then streams `--frames` frames of 392x518 (random, the same on both) after one
warm-up frame; reported: ms a frame (median), peak RSS, and the bytes of the state / caches.
Both sides' weights are seeded random (the timing does not read their values).
"""

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def ours(frames: np.ndarray, history: int, dtype: str, attention: str) -> dict:
    """Seconds a frame of the full model's jitted step from a state holding `history` frames."""
    import jax
    import jax.numpy as jnp

    from rvggt_jax.config import RetrievalConfig, StreamOptions
    from rvggt_jax.params import init_params
    from rvggt_jax.presets import resolve_config
    from rvggt_jax.state import init_state
    from rvggt_jax.stream import resolve_options, step

    cfg = resolve_config("full")
    hw = frames.shape[1:3]
    capacity = history + len(frames) + 1  # nothing is evicted while timing
    params = init_params(cfg, jax.random.key(0))
    retrieval = RetrievalConfig(policy="segment", top_k=history - 1, anchor=1)
    options = resolve_options(StreamOptions(dtype=dtype, retrieval=retrieval, attention=attention), cfg, hw, capacity)

    # The K/V stay zeros: the arithmetic costs the same whatever the values (random ones
    # built beside the zeros took 24 GB and the OOM killer's attention with the weights).
    state = init_state(cfg, hw, capacity, jnp.dtype(options.kv_dtype))
    ids = jnp.where(jnp.arange(capacity) < history, jnp.arange(capacity), state.frame_ids)
    desc = jax.random.normal(jax.random.key(1), state.key_desc.shape, state.key_desc.dtype)
    state = state.replace(key_desc=desc, frame_ids=ids, num_frames=jnp.int32(history))
    state_bytes = sum(a.nbytes for a in jax.tree.leaves(state))
    run = jax.jit(lambda p, s, im: step(p, s, im, cfg=cfg, options=options), donate_argnums=1)
    start = time.perf_counter()
    state, out = run(params, state, jnp.asarray(frames[0]))  # the warm-up frame: compile included
    jax.block_until_ready(out)
    first = time.perf_counter() - start
    seconds = []
    for image in frames[1:]:
        start = time.perf_counter()
        state, out = run(params, state, jnp.asarray(image))
        jax.block_until_ready(out)
        seconds.append(time.perf_counter() - start)
    return {
        "ms_per_frame": 1e3 * statistics.median(seconds),
        "ms_each_frame": [1e3 * s for s in seconds],
        "first_frame_s_incl_compile": first,
        "state_bytes": state_bytes,
        "capacity": capacity,
        "attention": options.attention,
        "dtype": dtype,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def official(args, frames: np.ndarray, folder: Path) -> dict:
    path, out = folder / "frames.npz", folder / "official.npz"
    np.savez(path, frames=frames.transpose(0, 3, 1, 2))
    runner = str(REPO / "experiments" / "official_runner.py")
    cmd = [args.official_python, runner, "steady", "--checkout", args.official, "--history", str(args.history)]
    subprocess.run([*cmd, "--frames", str(path), "--out", str(out)], check=True)
    r = np.load(out)
    seconds = r["frame_seconds"][1:]  # the first timed frame warms torch's allocator up
    return {
        "ms_per_frame": 1e3 * float(np.median(seconds)),
        "ms_each_frame": [1e3 * float(s) for s in r["frame_seconds"]],
        "cache_bytes": int(r["cache_bytes"]),
        "peak_rss_mib": float(r["peak_rss_mib"]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--official", help="a RetrieveVGGT checkout (optional: ours alone without it)")
    ap.add_argument("--official-python", default=sys.executable)
    ap.add_argument("--history", type=int, default=48, help="frames already cached: the budget reached")
    ap.add_argument("--frames", type=int, default=3, help="timed frames a side (after one warm-up)")
    ap.add_argument("--size", default="392x518", help="HxW")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--attention", default="auto")
    ap.add_argument("--out", default="runs/full_side_by_side")
    ap.add_argument("--ours-only", type=Path, help=argparse.SUPPRESS)  # the child process: ours, to this JSON
    args = ap.parse_args(argv)
    from rvggt_jax.attention_choice import machine_fingerprint

    h, w = (int(v) for v in args.size.lower().split("x"))
    frames = np.random.default_rng(0).uniform(0, 1, (args.frames + 2, h, w, 3)).astype(np.float32)
    if args.ours_only:
        args.ours_only.write_text(json.dumps(ours(frames[1:], args.history, args.dtype, args.attention)))
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine_fingerprint(), "size_hw": [h, w], "history": args.history}
    # Ours first, in a process of its own: its memory is given back before the official
    # side's (each needs some 17 GB at 392x518 with 48 frames cached).
    with tempfile.TemporaryDirectory() as tmp:
        ours_json = Path(tmp) / "ours.json"
        cmd = [sys.executable, "-m", "experiments.full_side_by_side", "--ours-only", str(ours_json)]
        cmd += ["--history", str(args.history), "--dtype", args.dtype, "--attention", args.attention]
        subprocess.run([*cmd, "--frames", str(args.frames), "--size", args.size], check=True, cwd=REPO)
        result["ours"] = json.loads(ours_json.read_text())
        print(f"ours: {result['ours']['ms_per_frame']:.0f} ms a frame", flush=True)
        if args.official:
            result["official"] = official(args, frames, Path(tmp))
            print(f"official: {result['official']['ms_per_frame']:.0f} ms a frame", flush=True)
    if args.official:
        result["ours_over_official"] = result["ours"]["ms_per_frame"] / result["official"]["ms_per_frame"]
    (out / f"full_side_by_side_{args.dtype}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
