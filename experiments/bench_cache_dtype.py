"""The K/V cache's precision, side by side in one run: for float32 compute and each cache
dtype (float32, bfloat16, int8), on the official retrieval fixture (24 frames, segment
sampling, budget 5) against the official float32 outputs:
  - the max relative error of each output (max |ours - official| / max |official|);
  - the frames whose selections equal the official record (of 23);
  - the bytes a slot adds to the state at 518x392 for the full 1.2B model (shapes only);
  - the ms of one full-model global layer's attention at 392x518 (1041 tokens a frame,
    16 heads of 64, budget 48: the cache's reads) per CPU backend ("cpu-flash" reads the
    compact cache in its kernel; "blocked" dequantises one block of frames at a time).

  python -m experiments.bench_cache_dtype --out runs/cache_dtype.json
  RVGGT_CPU_FLASH_MARCH=haswell XLA_FLAGS=--xla_cpu_max_isa=AVX2 \\
    python -m experiments.bench_cache_dtype --out runs/cache_dtype_avx2.json
"""

import argparse
import json
import os
from pathlib import Path

import jax
import numpy as np

CACHE_DTYPES = ("float32", "bfloat16", "int8")


def fixture_errors(reference: Path, backend: str) -> dict:
    import rvggt_jax
    from rvggt_jax.parity import max_relative_error
    from rvggt_jax.retrieval import RetrievalConfig
    from rvggt_jax.stream import PREDICTIONS

    cfg, params = rvggt_jax.load(
        reference / "tiny_checkpoint.safetensors", rvggt_jax.ModelConfig.from_json(reference / "tiny_config.json")
    )
    ref = np.load(reference / "tiny_stream_retrieve.npz")
    official = json.loads((reference / "tiny_stream_retrieve_selection.json").read_text())
    official = official["selected_history_indices_per_frame_from_frame_1"]
    rows = {}
    for cache in CACHE_DTYPES:
        options = rvggt_jax.StreamOptions(
            retrieval=RetrievalConfig(policy="segment", top_k=4, anchor=1), attention=backend, cache_dtype=cache
        )
        _, out = rvggt_jax.stream(params, ref["frames"].transpose(0, 2, 3, 1), cfg=cfg, options=options)
        picked = [[int(f) for f in row if f >= 0] for row in np.asarray(out.selected)[1:]]
        rows[cache] = {
            "max_rel_error": {k: max_relative_error(out[k], ref[k]) for k in PREDICTIONS},
            "selections_equal": sum(a == b for a, b in zip(picked, official)),
            "selections": len(official),
        }
    return rows


def slot_bytes() -> dict:
    from rvggt_jax.config import ModelConfig
    from rvggt_jax.state import init_state

    cfg = ModelConfig.streamvggt()
    out = {}
    for cache in CACHE_DTYPES:
        one, two = (jax.eval_shape(lambda c=c, d=cache: init_state(cfg, (392, 518), c, d)).nbytes for c in (1, 2))
        out[cache] = two - one
    return out


def layer_ms(backends) -> dict:
    from rvggt_jax.attention_choice import AttentionShape, time_backend

    out = {}
    for backend in backends:
        for cache in CACHE_DTYPES:
            shape = AttentionShape(heads=16, head_dim=64, tokens=1041, history=48, dtype="float32", cache_dtype=cache)
            out[f"{backend} {cache}"] = time_backend(backend, shape, reps=5)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference", default=str(Path(__file__).resolve().parents[2] / "shared/fixtures/reference"))
    ap.add_argument("--backends", nargs="+", default=["cpu-flash", "blocked"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    jax.config.update("jax_platforms", "cpu")
    from rvggt_jax import attention_choice
    from rvggt_jax.kernels import cpu_flash

    cpu_flash.prepare()
    result = {
        "machine": attention_choice.machine_fingerprint(),
        "march": cpu_flash.default_march(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "fixture": {backend: fixture_errors(Path(args.reference), backend) for backend in ("xla", "cpu-flash")},
        "slot_bytes_full_model_518x392": slot_bytes(),
        "layer_ms_full_model_392x518_budget48": layer_ms(args.backends),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
