"""How long one stream step takes to trace and compile (XLA:CPU here), per part of the
model: the whole step, then the step with the DPT heads and then also the camera head
replaced by zeros of their shapes (what is left is DINO, the aggregator, retrieval and
the state's bookkeeping). Compile time is the first frame's wait and most of the test
suite's time.

  python -m experiments.bench_compile --out runs/compile.json              # the fixtures' tiny model
  python -m experiments.bench_compile --preset streamvggt --size 28x28 --out runs/compile_full.json
"""

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp


def compile_seconds(fn, *args) -> dict:
    t = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    traced = time.perf_counter()
    lowered.compile()
    return {"trace_lower_s": round(traced - t, 2), "compile_s": round(time.perf_counter() - traced, 2)}


def zeros_like_output(real):
    """A stand-in for a model part: zeros of its outputs' shapes (its inputs still used)."""

    def stub(p, cfg, x, *rest):
        out = jax.eval_shape(lambda: real(p, cfg, x, *rest))
        used = jnp.sum(jax.tree.leaves(x)[0]) * 0
        return jax.tree.map(lambda o: jnp.zeros(o.shape, o.dtype) + used.astype(o.dtype), out)

    return stub


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", default=str(Path(__file__).resolve().parents[2] / "shared/fixtures/reference"))
    ap.add_argument("--preset", help="a preset (random weights) instead of the fixtures' tiny model")
    ap.add_argument("--size", default="56x70", help="frame H x W")
    ap.add_argument("--capacity", type=int, default=6)
    ap.add_argument("--attention", default="xla")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    import rvggt_jax
    from rvggt_jax.attention_choice import machine_fingerprint
    from rvggt_jax.config import ModelConfig
    from rvggt_jax.params import init_params
    from rvggt_jax.state import init_state
    from rvggt_jax.stream import resolve_options, step

    if args.preset:
        cfg = getattr(ModelConfig, args.preset)()
        params = jax.eval_shape(lambda: init_params(cfg, jax.random.PRNGKey(0)))  # shapes: nothing runs
    else:
        ref = Path(args.reference)
        cfg, params = rvggt_jax.load(
            ref / "tiny_checkpoint.safetensors", ModelConfig.from_json(ref / "tiny_config.json")
        )
    hw = tuple(int(v) for v in args.size.lower().split("x"))
    options = resolve_options(rvggt_jax.StreamOptions(attention=args.attention), cfg, hw, args.capacity)
    state = jax.eval_shape(lambda: init_state(cfg, hw, args.capacity))
    image = jax.ShapeDtypeStruct((*hw, 3), jnp.float32)

    def whole():  # a new function each time: jit would reuse an earlier trace of the same one
        return lambda p, s, x: step(p, s, x, cfg=cfg, options=options)

    stream_module = sys.modules["rvggt_jax.stream"]
    rows = {"step": compile_seconds(whole(), params, state, image)}
    real_dpt, real_camera = stream_module.dpt_head, stream_module.camera_head
    try:
        stream_module.dpt_head = zeros_like_output(real_dpt)
        rows["step without the DPT heads"] = compile_seconds(whole(), params, state, image)
        stream_module.camera_head = zeros_like_output(real_camera)
        rows["step without the DPT and camera heads"] = compile_seconds(whole(), params, state, image)
    finally:
        stream_module.dpt_head, stream_module.camera_head = real_dpt, real_camera
    record = {
        "model": args.preset or "fixtures' tiny",
        "size_hw": list(hw),
        "capacity": args.capacity,
        "attention": options.attention,
        "machine": machine_fingerprint(),
        "jax": jax.__version__,
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=1))
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
