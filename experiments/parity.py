"""Parity commands against the official PyTorch outputs (stable interface).

  python -m experiments.parity stream --checkpoint CKPT --config CONFIG.json \
      --frames IN.npz --out OUT.npz [--dtype float32|bfloat16]

reads `frames` ([T, 3, H, W] float32 in [0, 1]) from IN.npz, streams them, writes the
five outputs (frame axis first) to OUT.npz and, when IN.npz also holds them, prints
the max relative error of each (max |ours - ref| / max |ref|) and exits 1 if any
exceeds 1e-4. Errors in the input give one line and exit 2.
"""

import argparse
import os
import sys
from pathlib import Path

import numpy as np

TOLERANCE = 1e-4


def max_relative_error(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        return float("inf")
    return float(np.max(np.abs(ours - ref)) / max(np.max(np.abs(ref)), 1e-30))


def _save_npz_atomic(path: Path, arrays: dict):
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def cmd_stream(args) -> int:
    import jax.numpy as jnp

    import rvggt_jax
    from rvggt_jax.stream import OUTPUT_NAMES

    cfg = rvggt_jax.ModelConfig.from_json(args.config) if args.config else None
    cfg, params = rvggt_jax.load(args.checkpoint, cfg)
    data = np.load(args.frames)
    if "frames" not in data.files:
        raise ValueError(f"{args.frames} has no 'frames' array")
    frames = np.asarray(data["frames"], np.float32)
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be [T, 3, H, W], got {frames.shape}")
    cfg.check_image_size(*frames.shape[2:])
    options = rvggt_jax.StreamOptions(dtype=args.dtype)
    _, out = rvggt_jax.stream(params, jnp.asarray(frames.transpose(0, 2, 3, 1)), cfg=cfg, options=options)
    arrays = {k: np.asarray(out[k]) for k in OUTPUT_NAMES}
    _save_npz_atomic(Path(args.out), arrays)
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v.shape}" for k, v in arrays.items()))
    failed = 0
    for k in OUTPUT_NAMES:
        if k in data.files:
            err = max_relative_error(arrays[k], data[k])
            ok = err <= TOLERANCE
            failed += not ok
            print(f"{k:18s} max rel err {err:.3e}  {'ok' if ok else 'FAIL'}")
    return 1 if failed else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.parity")
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("stream", help="stream frames and compare with reference outputs")
    s.add_argument("--checkpoint", required=True, help=".pth, .safetensors or converted file")
    s.add_argument("--config", help="model config JSON (needed for non-standard official checkpoints)")
    s.add_argument("--frames", required=True, help="npz with 'frames' [T, 3, H, W]")
    s.add_argument("--out", required=True, help="output npz")
    s.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    s.set_defaults(run=cmd_stream)
    args = ap.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, OSError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
