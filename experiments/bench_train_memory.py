"""Compiled memory of one training step against clip length, with and without remat.

  python -m experiments.bench_train_memory --config synthetic --frames 4 8 16 32 --out runs/train_memory

For each clip length S and remat off / on, lowers and compiles `trainer.train_step`
(batch 1, the preset's frame size) and reads XLA's own accounting
(`compiled.memory_analysis()`): temporaries (the activations kept for the backward pass
and the backward's own buffers), arguments (parameters, optimiser state, the batch) and
outputs. Nothing runs, so the numbers are what the compiler plans for this backend.
Writes results.json and a table (README-ready markdown) to --out.
"""

import argparse
import json
import platform
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax.files import atomic_write
from rvggt_jax.params import init_params
from rvggt_jax.presets import PRESETS
from rvggt_jax.training.trainer import Batch, TrainConfig, init_state, train_step

MIB = 2**20


def compiled_memory(cfg, size: tuple[int, int], frames: int, remat: bool) -> dict:
    """XLA's memory analysis (MiB) of one train step on a batch of one clip."""
    tc = TrainConfig(steps=10, batch=1, remat=remat)
    params = jax.eval_shape(lambda: init_params(cfg, jax.random.key(0)))
    state = jax.eval_shape(lambda p: init_state(tc, p), params)
    h, w = size
    batch = Batch(
        images=jax.ShapeDtypeStruct((1, frames, h, w, 3), jnp.uint8),
        depth=jax.ShapeDtypeStruct((1, frames, h, w), jnp.float32),
        c2w=jax.ShapeDtypeStruct((1, frames, 4, 4), jnp.float32),
        intrinsics=jax.ShapeDtypeStruct((1, frames, 3, 3), jnp.float32),
    )
    compiled = jax.jit(lambda s, b, lr: train_step(s, b, lr, cfg, tc)).lower(state, batch, np.float32(tc.lr)).compile()
    m = compiled.memory_analysis()
    return {
        "frames": frames,
        "remat": remat,
        "temp_mib": m.temp_size_in_bytes / MIB,
        "argument_mib": m.argument_size_in_bytes / MIB,
        "output_mib": m.output_size_in_bytes / MIB,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="synthetic", choices=sorted(PRESETS))
    ap.add_argument("--frames", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--out", default="runs/train_memory")
    args = ap.parse_args(argv)
    cfg, size = PRESETS[args.config]
    rows = []
    for frames in args.frames:
        for remat in (False, True):
            row = compiled_memory(cfg, size, frames, remat)
            rows.append(row)
            print(json.dumps(row), flush=True)
    lines = [
        "| clip frames | temporaries, no remat (MiB) | temporaries, remat (MiB) | ratio |",
        "|---:|---:|---:|---:|",
    ]
    for frames in args.frames:
        off, on = (next(r for r in rows if r["frames"] == frames and r["remat"] == x) for x in (False, True))
        lines.append(
            f"| {frames} | {off['temp_mib']:.1f} | {on['temp_mib']:.1f} | {on['temp_mib'] / off['temp_mib']:.2f} |"
        )
    table = "\n".join(lines)
    print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = {
        "cpu": platform.processor() or platform.machine(),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
    }
    atomic_write(
        out / "results.json",
        json.dumps({"config": args.config, "size": size, "machine": machine, "rows": rows}, indent=1),
    )
    atomic_write(out / "table.md", table + "\n")
    slope = np.polyfit(args.frames, [r["temp_mib"] for r in rows if not r["remat"]], 1)[0]
    print(f"no remat: {slope:.1f} MiB of temporaries per clip frame")


if __name__ == "__main__":
    main()
