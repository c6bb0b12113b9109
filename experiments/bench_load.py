"""How long `rvggt_jax.load` takes for the full 1.2B architecture: a randomly initialised
checkpoint in the official key layout (the fixtures' manifest), loaded in a fresh process
each repeat (as every `rvggt reconstruct` does), weights on the device at the end.

  python -m experiments.bench_load --out runs/load                   # bfloat16 file (2.5 GB)
  python -m experiments.bench_load --dtype float32 --out runs/load   # float32 file (4.8 GB)
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

_CHILD = """
import sys, time
start = time.perf_counter()
import jax, rvggt_jax
imported = time.perf_counter()
cfg, params = rvggt_jax.load(sys.argv[1])
jax.block_until_ready(params)
print(round(imported - start, 2), round(time.perf_counter() - imported, 2))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", default=str(Path(__file__).resolve().parents[2] / "shared/fixtures/reference"))
    ap.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="runs/load")
    args = ap.parse_args(argv)
    import ml_dtypes

    from rvggt_jax.attention_choice import machine_fingerprint
    from rvggt_jax.testing import write_official_checkpoint

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = json.loads((Path(args.reference) / "streamvggt_state_dict_manifest.json").read_text())
    checkpoint = out / f"official_random_{args.dtype}.safetensors"
    if not checkpoint.is_file():
        dtype = ml_dtypes.bfloat16 if args.dtype == "bfloat16" else np.float32
        write_official_checkpoint(checkpoint, {k: tuple(v["shape"]) for k, v in manifest.items()}, dtype=dtype)
    runs = []
    for _ in range(args.repeats):
        done = subprocess.run([sys.executable, "-c", _CHILD, str(checkpoint)], capture_output=True, text=True)
        if done.returncode:
            sys.exit(done.stderr[-2000:])
        imported, loaded = (float(v) for v in done.stdout.split())
        runs.append({"import_s": imported, "load_s": loaded})
    record = {
        "file": checkpoint.name,
        "file_bytes": checkpoint.stat().st_size,
        "machine": machine_fingerprint(),
        "runs": runs,
    }
    (out / f"bench_load_{args.dtype}.json").write_text(json.dumps(record, indent=1))
    print(json.dumps(record["runs"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
