"""Peak host memory of `rvggt reconstruct` against the video's length (bounded export).

  python -m experiments.bench_export --frames 200 2000 --out runs/bench_export

Writes a folder of synthetic 70x56 frames, then runs the real command (a fresh process
per length, the fixtures' tiny checkpoint, every point kept by --conf 0) and reads the
peak RSS and point counts from each run.json. Prints one JSON line per run and writes
results.json.
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "reference"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--max-points", type=int, default=200_000)
    ap.add_argument("--reference", default=str(REFERENCE), help="folder of the tiny checkpoint and config")
    ap.add_argument("--out", default="runs/bench_export")
    args = ap.parse_args(argv)
    import cv2

    from rvggt_jax.files import write_json

    out = Path(args.out)
    images = out / "frames"
    images.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, (56, 70 + max(args.frames), 3), dtype=np.uint8)
    for i in range(max(args.frames)):
        path = images / f"f_{i:05d}.png"
        if not path.exists():
            cv2.imwrite(str(path), texture[:, i : i + 70])
    rows = []
    for n in args.frames:
        run_dir = out / f"run_{n}"
        cmd = [
            sys.executable,
            "-m",
            "rvggt_jax.cli",
            "reconstruct",
            str(images),
            "--max-frames",
            str(n),
            "--weights",
            str(Path(args.reference) / "tiny_checkpoint.safetensors"),
            "--config",
            str(Path(args.reference) / "tiny_config.json"),
            "--size",
            "70",
            "--top-k",
            "4",
            "--capacity",
            "16",
            "--chunk",
            "20",
            "--conf",
            "0",
            "--max-points",
            str(args.max_points),
            "--out",
            str(run_dir),
            "--overwrite",
        ]
        subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        run = json.loads((run_dir / "run.json").read_text())
        row = {
            "frames": n,
            "peak_rss_mib": run["peak_memory"]["host_rss_mib"],
            "points_kept": run["point_export"]["kept_points"],
            "points_written": run["points"],
            "total_s": run["timings"]["total_s"],
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    write_json(
        out / "results.json",
        {"machine": os.uname().machine, "cpus": os.cpu_count(), "runs": rows, "max_points": args.max_points},
    )


if __name__ == "__main__":
    main()
