"""One global layer's attention, per CPU backend and against torch's fused kernel.

For each shape (heads, tokens a frame, history frames, head dim): the ms of one layer's
history attention (over the frame's own keys and N history frames) plus a frame block's
self-attention, as `attention "auto"` measures them (`attention_choice.time_backend`),
for "cpu-flash" (the build of $RVGGT_CPU_FLASH_MARCH, default native), "blocked" and
"xla"; with --torch-python, torch's `scaled_dot_product_attention` on the same shapes in
that Python (the same two calls). One process per ISA setting:

  python -m experiments.bench_attention --torch-python TORCH_PY --out runs/attn_native.json
  # AVX2 on an AVX-512 machine: our kernel built -march=haswell, XLA's generated code and
  # torch's kernels capped at AVX2
  RVGGT_CPU_FLASH_MARCH=haswell XLA_FLAGS=--xla_cpu_max_isa=AVX2 ATEN_CPU_CAPABILITY=avx2 \\
    ONEDNN_MAX_CPU_ISA=AVX2 python -m experiments.bench_attention --torch-python TORCH_PY --out runs/attn_avx2.json
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

# (heads, tokens a frame, history frames, Dh): mid at 196x266 with budget 48, mid and
# full at 392x518 with budget 16.
SHAPES = [(8, 271, 48, 32), (8, 1041, 16, 32), (16, 1041, 16, 64)]


def torch_sdpa_ms(shapes, reps: int) -> list[float]:
    """In a Python with torch: median ms of SDPA over own + history keys plus SDPA over
    own keys, per shape."""
    import statistics
    import time

    import torch
    import torch.nn.functional as F

    out = []
    for h, p, n, dh in shapes:
        g = torch.Generator().manual_seed(0)
        q = torch.randn(1, h, p, dh, generator=g)
        k, v = torch.randn(1, h, (n + 1) * p, dh, generator=g), torch.randn(1, h, (n + 1) * p, dh, generator=g)
        own_k, own_v = k[:, :, :p].contiguous(), v[:, :, :p].contiguous()

        def layer(q=q, k=k, v=v, own_k=own_k, own_v=own_v):
            return F.scaled_dot_product_attention(q, k, v) + F.scaled_dot_product_attention(q, own_k, own_v)

        with torch.inference_mode():
            layer()
            times = []
            for _ in range(reps):
                start = time.perf_counter()
                layer()
                times.append((time.perf_counter() - start) * 1e3)
        out.append(statistics.median(times))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--backends", nargs="+", default=["cpu-flash", "blocked", "xla"])
    ap.add_argument("--torch-python", default=None, help="a Python with torch, for torch's SDPA on the same shapes")
    ap.add_argument("--torch-only", action="store_true", help=argparse.SUPPRESS)  # the torch side's own run
    ap.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    args = ap.parse_args(argv)
    if args.torch_only:
        print(json.dumps(torch_sdpa_ms(SHAPES, args.reps)))
        return 0

    from rvggt_jax import attention_choice
    from rvggt_jax.attention_choice import AttentionShape
    from rvggt_jax.kernels import cpu_flash

    build = cpu_flash.prepare()
    rows = []
    for h, p, n, dh in SHAPES:
        shape = AttentionShape(heads=h, head_dim=dh, tokens=p, history=n, dtype="float32")
        rows.append(
            {"shape": [h, p, n, dh], **{b: attention_choice.time_backend(b, shape, args.reps) for b in args.backends}}
        )
    if args.torch_python:
        done = subprocess.run(
            [args.torch_python, "-m", "experiments.bench_attention", "--torch-only", "--reps", str(args.reps)],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parents[1],
        )
        if done.returncode:
            raise SystemExit(f"error: the torch side failed: {done.stderr.strip().splitlines()[-1:]}")
        for row, ms in zip(rows, json.loads(done.stdout.strip().splitlines()[-1])):
            row["torch SDPA"] = ms
    machine = attention_choice.machine_fingerprint()
    print(f"{machine['cpu']}, {machine['threads']} threads; cpu-flash: {build.isa} build (-march={build.march})")
    names = [k for k in rows[0] if k != "shape"]
    print("| heads, tokens, history, Dh | " + " | ".join(names) + " |")
    for row in rows:
        print(f"| {', '.join(map(str, row['shape']))} | " + " | ".join(f"{row[k]:.1f}" for k in names) + " |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"machine": machine, "isa": build.isa, "march": build.march, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
