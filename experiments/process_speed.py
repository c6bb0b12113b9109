"""Speed the way a user runs it: whole processes, ours and the official code side by side.

  python -m experiments.bench_speed --whole-process --config mid --size 196x266 \
      --lengths 50 90 --policies segment --top-k 47 --official /path/to/RetrieveVGGT \
      --official-python /path/to/python-with-torch --out runs/process_speed_mid_196

Each program streams T_short and then T_long frames of the same random video with the same
weights (the official random init of `experiments/official_runner.py init`, converted for
ours), in a process of its own; a frame costs (wall(T_long) - wall(T_short)) /
(T_long - T_short), so start-up, imports and weight loading cancel, and so does the
compile where it does not depend on T (the tool's chunks; the parity stream compiles one
scan per T, about the same program). Before the timed runs each program runs each length
once untimed (the warm-up: the kernel build, `auto`'s timing and the tool's compile cache
are then on disk, as on a user's second run; the parity stream keeps no compile cache).
Programs:
  - official: `experiments/official_runner.py run` (the official `inference()`);
  - parity: `python -m experiments.parity stream` (ours, one jitted scan of the frames);
  - reconstruct: `rvggt reconstruct` on a folder of PNGs (ours, everything a user gets:
    decoding, chunks, the exports written).
Repeats interleave the programs (official, parity, reconstruct, official, ...) so a drift of
the machine's speed reaches all of them; the median of the repeats is reported, with each
process's wall time and peak RSS (`os.wait4`).
"""

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
PROGRAMS = ("official", "parity", "reconstruct")


def run_process(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS MiB) of one process; its output is dropped, a failure raises.
    Its stderr goes to a file, read once it has ended (a pipe read only then would block a
    child that writes more than the pipe holds)."""
    with tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=REPO)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        if os.waitstatus_to_exitcode(status) != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(cmd[:4])} ... failed:\n{err.read().decode(errors='replace')[-2000:]}")
    return wall, usage.ru_maxrss / 1024  # Linux reports KiB


def write_inputs(frames: np.ndarray, lengths: list[int], folder: Path) -> None:
    """frames float32 [T, H, W, 3] in [0, 1]: for each length, frames_T.npz ([T, 3, H, W],
    the parity and official runners' input) and images_T/ (PNGs, the tool's input; the
    same frames, rounded to 8 bits)."""
    for t in lengths:
        np.savez(folder / f"frames_{t}.npz", frames=frames[:t].transpose(0, 3, 1, 2))
        images = folder / f"images_{t}"
        images.mkdir(exist_ok=True)
        for i, f in enumerate(frames[:t]):
            cv2.imwrite(str(images / f"{i:05d}.png"), cv2.cvtColor(np.uint8(f * 255 + 0.5), cv2.COLOR_RGB2BGR))


def command(program: str, t: int, folder: Path, args) -> list[str]:
    """The command line of one program streaming t frames (`args`: bench_speed's)."""
    weights, config = str(folder / "weights.safetensors"), str(folder / "config.json")
    policy = ["--policy", args.policies[0], "--top-k", str(args.top_k), "--anchor", str(args.anchor)]
    frames = str(folder / f"frames_{t}.npz")
    if program == "official":
        runner = str(REPO / "experiments" / "official_runner.py")
        head = [args.official_python, runner, "run", "--checkout", args.official]
        return [
            *head,
            "--config",
            config,
            "--weights",
            weights,
            "--frames",
            frames,
            "--out",
            str(folder / "o.npz"),
            *policy,
        ]
    ours = ["--attention", args.attention, "--dtype", args.dtype]
    if program == "parity":
        head = [sys.executable, "-m", "experiments.parity", "stream", "--checkpoint", weights, "--config", config]
        return [*head, "--frames", frames, "--out", str(folder / "p.npz"), *policy, *ours]
    images = folder / f"images_{t}"
    width = str(cv2.imread(str(images / "00000.png")).shape[1])
    head = [sys.executable, "-m", "rvggt_jax.cli", "reconstruct", str(images), "--weights", weights, "--config", config]
    return [*head, "--size", width, "--out", str(folder / "out"), "--overwrite", *policy, *ours]


def measure(args, folder: Path, programs: list[str]) -> dict:
    """{program: {ms_per_frame, wall_s: {T: [one per repeat]}, peak_rss_mib: {T: max}}}."""
    short, long = min(args.lengths), max(args.lengths)
    walls = {p: {short: [], long: []} for p in programs}
    rss = {p: {short: 0.0, long: 0.0} for p in programs}
    for p in programs:  # the warm-up: each length once (a program compiled per length is then cached too)
        for t in (short, long):
            run_process(command(p, t, folder, args))
    for rep in range(args.repeats):
        for p in programs:
            for t in (short, long):
                wall, peak = run_process(command(p, t, folder, args))
                walls[p][t].append(wall)
                rss[p][t] = max(rss[p][t], peak)
                print(f"repeat {rep + 1}: {p} T={t}: {wall:.1f} s, peak RSS {peak:.0f} MiB", flush=True)
    per_frame = lambda p: [1e3 * (b - a) / (long - short) for a, b in zip(walls[p][short], walls[p][long])]  # noqa: E731
    return {
        p: {
            "ms_per_frame": float(np.median(per_frame(p))),
            "ms_per_frame_each_repeat": per_frame(p),
            "wall_s": {str(t): walls[p][t] for t in (short, long)},
            "peak_rss_mib": {str(t): rss[p][t] for t in (short, long)},
            "command_T_long": " ".join(command(p, long, folder, args)),
        }
        for p in programs
    }


def main(args, cfg, frames: np.ndarray, meta: dict, folder: Path, out: Path) -> None:
    """bench_speed's --whole-process: `folder` holds config.json and weights.safetensors."""
    if len(set(args.lengths)) != 2:
        raise SystemExit("error: --whole-process takes two --lengths (T_short T_long)")
    if len(args.policies) != 1:
        raise SystemExit("error: --whole-process takes one --policies (e.g. --policies segment)")
    write_inputs(frames, sorted(set(args.lengths)), folder)
    programs = [p for p in PROGRAMS if p != "official" or args.official]
    results = {"meta": {**meta, "mode": "whole-process", "repeats": args.repeats}, "programs": {}}
    results["programs"] = measure(args, folder, programs)
    ms = {p: r["ms_per_frame"] for p, r in results["programs"].items()}
    if "official" in ms:
        results["ours_over_official"] = {p: ms[p] / ms["official"] for p in ms if p != "official"}
    (out / "results_process.json").write_text(json.dumps(results, indent=1))
    line = ", ".join(f"{p} {v:.0f} ms" for p, v in ms.items())
    ratios = ", ".join(f"{p}/official {v:.3f}" for p, v in results.get("ours_over_official", {}).items())
    print(f"a frame, whole processes: {line}; {ratios}\nwrote {out / 'results_process.json'}")
