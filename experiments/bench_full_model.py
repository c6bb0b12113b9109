"""The full 1.2B model through the real tool: `rvggt convert` of a randomly initialised
official checkpoint, then `rvggt reconstruct` with default options at the model's 518-pixel
width, each in its own process as a user runs them.

The checkpoint is the official format itself: `experiments/official_runner.py checkpoint`
(the official `StreamVGGT()` class, seeded random weights, `torch.save`), given here with
--checkpoint. Without one, --manifest writes the official keys and shapes as float16
.safetensors (`rvggt_jax.testing.write_official_checkpoint`), no torch needed.

Reports (and writes to --out/bench_full_model.json): conversion time and peak RSS; frames,
first chunk time (compile included), steady frames/s, peak RSS, the state's bytes and the
capacity the tool chose, from the run's own run.json.

    python experiments/official_runner.py checkpoint --checkout ../RetrieveVGGT --weights runs/full/checkpoints.pth
    python -m experiments.bench_full_model --checkpoint runs/full/checkpoints.pth --frames 16 --out runs/full
"""

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _child_peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="an official-format .pth (official_runner.py checkpoint)")
    ap.add_argument("--manifest", default=None, help="without --checkpoint: the official key manifest JSON")
    ap.add_argument("--frames", type=int, default=16, help="frames of the input (default 16: two chunks of 8)")
    ap.add_argument("--input-size", default="640x480", help="WxH of the input frames (default 640x480)")
    ap.add_argument("--out", default="runs/bench_full_model")
    args = ap.parse_args(argv)
    from rvggt_jax.attention_choice import machine_fingerprint
    from rvggt_jax.testing import write_images, write_official_checkpoint

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.checkpoint:
        checkpoint = Path(args.checkpoint)
    elif args.manifest:
        manifest = json.loads(Path(args.manifest).read_text())
        checkpoint = write_official_checkpoint(
            out / "official_random.safetensors",
            {k: tuple(v["shape"]) for k, v in manifest.items()},
            dtype=np.float16,  # the file its BENCHMARKS rows were measured with
        )
    else:
        ap.error("give --checkpoint (official .pth) or --manifest")
    w, h = (int(v) for v in args.input_size.lower().split("x"))
    frames = write_images(out / "frames", args.frames, size=(w, h))
    converted = out / "converted.safetensors"
    cli = [sys.executable, "-m", "rvggt_jax.cli"]

    t = time.perf_counter()
    subprocess.run([*cli, "convert", str(checkpoint), str(converted), "--overwrite", "--quiet"], check=True)
    convert_s, convert_rss = time.perf_counter() - t, _child_peak_mib()

    t = time.perf_counter()
    run_dir = out / "reconstruct"
    command = [*cli, "reconstruct", str(frames), "--weights", str(converted), "--out", str(run_dir), "--overwrite"]
    subprocess.run(command, check=True)
    wall_s = time.perf_counter() - t
    record = json.loads((run_dir / "run.json").read_text())
    result = {
        "machine": machine_fingerprint(),  # the CPU, its vector ISA, threads, kernel build
        "checkpoint": {"path": str(checkpoint), "bytes": checkpoint.stat().st_size},
        "convert": {"seconds": convert_s, "peak_rss_mib": convert_rss},
        "reconstruct": {
            "command": "rvggt " + " ".join(command[3:]),
            "wall_s_incl_start": wall_s,
            "frames": record["frames"],
            "image_size_hw": record["image_size_hw"],
            "parameters": record["model"]["parameters"],
            "capacity": record["stream"]["capacity"],
            "capacity_from": record["stream"]["capacity_from"],
            "state_bytes": record["stream"]["state_bytes"],
            "attention": record["stream"]["attention"],
            "chunk": record["settings"]["chunk"],
            **record["timings"],
            "peak_rss_mib": record["peak_memory"]["host_rss_mib"],
        },
    }
    (out / "bench_full_model.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
