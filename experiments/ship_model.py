"""Ships a trained run as the packaged `--weights synthetic` model, with its model card.

  python -m experiments.ship_model --run runs/synthetic_stage1 --run runs/synthetic_stage2

The last --run's model.safetensors is the model; every --run's log and training record
(the command's settings, seeds, steps, wall time) go into the card. The card's metrics
are measured here, on the validation seeds (`training.validate.VALIDATION_SEEDS`, rooms no
training run draws), streamed as `rvggt reconstruct` streams (segment, budget 1 + 15):
rvggt_jax/weights/{synthetic.safetensors, synthetic_metrics.json, MODEL_CARD.md}.
"""

import argparse
import json
import os
import platform
import shutil
from pathlib import Path

import jax

import rvggt_jax
from rvggt_jax.files import atomic_write
from rvggt_jax.presets import PRESETS
from rvggt_jax.safetensors_io import SafetensorsFile
from rvggt_jax.training import validate

WEIGHTS = Path(rvggt_jax.__file__).parent / "weights"
CARD_OPTIONS = {"policy": "segment", "top_k": 15}
SIZE = PRESETS["synthetic"][1]  # the frame size it trains and validates at


def measure(path: Path) -> dict:
    """Per-seed scores of the model at `path` on every validation loop."""
    cfg, params = rvggt_jax.load(path)
    options = validate.stream_options(**CARD_OPTIONS)
    return {
        str(spec.seed): validate.score_loop(params, cfg, SIZE, spec, options)
        for spec in (validate.LoopSpec(seed) for seed in validate.VALIDATION_SEEDS)
    }


def stage_record(run: Path) -> dict:
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    meta = json.loads(SafetensorsFile(run / "model.safetensors").metadata["training"])
    return {
        "run": run.name,
        "train": meta["train"],
        "data": meta["data"],
        "steps": rows[-1]["step"],
        "wall_hours": sum(r["s_per_step"] for r in rows) * (rows[1]["step"] - rows[0]["step"]) / 3600,
        "final_loss": sum(r["total"] for r in rows[-10:]) / len(rows[-10:]),
    }


def machine() -> str:
    """The CPU by name, family and model (/proc/cpuinfo), its cores, and jax's version."""
    info = {}
    if Path("/proc/cpuinfo").exists():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    name = info.get("model name") or platform.processor() or platform.machine()
    family = f"family {info['cpu family']} model {info['model']}" if "cpu family" in info else platform.machine()
    cores = f"{jax.local_device_count()} JAX CPU device(s) on {os.cpu_count()} cores"
    return f'"{name}" {family}, {cores}, jax {jax.__version__}'


def card(stages: list[dict], scores: dict, size_mb: float) -> str:
    mean = validate.mean_scores(list(scores.values()))
    lines = [
        "# The synthetic model (`--weights synthetic`)",
        "",
        "**Not the official StreamVGGT model.** A 3.8M-parameter StreamVGGT-shaped network (the `synthetic`",
        "preset: width 128, 4 aggregator blocks, 84x112 frames) trained from scratch on this machine on the",
        "procedural rooms of `rvggt_jax.data.scenes`, meant to let the tool reconstruct something real without",
        "the official checkpoint. **This one does not: it has collapsed to an input-blind predictor** (below).",
        "Real photographs are outside what it has seen; for real images use the official checkpoint",
        "(`rvggt convert`).",
        "",
        f"File: `synthetic.safetensors`, float16, {size_mb:.1f} MB.",
        f"Machine: {machine()}.",
        "",
        "## Training",
        "",
    ]
    for i, s in enumerate(stages, 1):
        t, d = s["train"], s["data"]
        lines += [
            f"Stage {i} (`{s['run']}`): {s['steps']} steps, batch {t['batch']} clips of {d['frames']} frames "
            f"({d['size'][0]}x{d['size'][1]}), AdamW lr {t['lr']} (warm-up {t['warmup']}, cosine), weight decay "
            f"{t['weight_decay']}, clip {t['clip_norm']}, seed {t['seed']}, max stride {d.get('max_stride', 4)}; "
            f"{s['wall_hours']:.2f} h; mean loss of the last 10 logged steps {s['final_loss']:.3f}.",
            "",
        ]
    lines += [
        "Commands (stage 2 starts from stage 1's export; both resume if stopped):",
        "",
        "```",
        "rvggt train --out runs/synthetic_stage1 --config synthetic --steps 3000 --frames 10 --batch 2 --lr 5e-4 \\",
        "  --checkpoint-every 100 --until 409",
        "rvggt train --out runs/synthetic_stage2 --weights runs/synthetic_stage1/model.safetensors \\",
        "  --config synthetic --steps 1200 --frames 10 --batch 2 --lr 3e-4 --warmup 0.02 --seed 1 --max-stride 2 \\",
        "  --checkpoint-every 100 --export-dtype float16",
        "```",
        "",
        "## Validation (its own seeds, never drawn in training)",
        "",
        "Each seed: a room walked as a loop twice in 48 frames at 84x112, streamed with segment retrieval at",
        "budget 1 + 15. Depth: per-frame median-scaled AbsRel and delta < 1.25. Pose: Sim(3) ATE and RPE as a",
        "fraction of the cameras' RMS spread, rotation RPE in degrees (`rvggt_jax/training/validate.py`).",
        "",
        "| seed | AbsRel | delta<1.25 | ATE / spread | RPE trans / spread | RPE rot (deg) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for seed, s in [*scores.items(), ("mean", mean)]:
        lines.append(
            f"| {seed} | {s['abs_rel']:.3f} | {s['delta_1_25']:.3f} | {s['ate']:.3f} | {s['rpe_trans']:.3f} | "
            f"{s['rpe_rot_deg']:.2f} |"
        )
    lines += [
        "",
        "Measured by `python -m experiments.ship_model` (the numbers in `synthetic_metrics.json`).",
        "",
        "## What it does not do",
        "",
        "- **It does not read its input.** `python -m experiments.diagnose_model --weights synthetic` on the",
        "  validation rooms: its last layer's tokens differ between frames by 0.5 % (camera token) and 2 %",
        "  (patch tokens) of their size, against 23 % and 44 % at random init. Its depth maps are nearly one",
        "  map (per-pixel spread over frames 0.07 of the truth's; random init 0.99), and its AbsRel (0.165) is",
        "  that of its own mean map (0.166), no better than the mean true map (0.160). Its camera is one pose",
        "  for every frame (translation spread 0.10 of the truth's), so the RPE rotation above is the walk's",
        "  own 15 degrees a frame and the ATE that of a still camera; retrieval has nothing to improve",
        "  (experiments/bench_loops.py).",
        "- Two causes in its training are fixed, for the next model: 76 % of its clips had a frame turned over",
        "  90 degrees from frame 0 (median 153; a pose no image pair can tell; clips now stay within 90,",
        "  `data.clips.MAX_TURN`), and the camera loss supervised only the head's last iteration without",
        "  VGGT's detach between iterations (now all four, weighted 0.6^(3-k), detached). A continuation of",
        "  this model on the fixed data (200 steps) stayed collapsed; training starts again from scratch.",
        "- Both stages drew their rooms from the generator as it was before `scenes.clear_of` (furniture",
        "  could stand on the walk, a few frames a few centimetres from a surface); the validation rooms above",
        "  are drawn by today's generator.",
        "- The wall times were taken with other work (tests, benchmarks) sharing the 2 cores at low priority.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, action="append", required=True, help="a training run folder, in order")
    ap.add_argument("--card-only", action="store_true", help="rewrite the card from synthetic_metrics.json")
    args = ap.parse_args(argv)
    model = args.run[-1] / "model.safetensors"
    if args.card_only:  # the card again from the measured synthetic_metrics.json
        scores = json.loads((WEIGHTS / "synthetic_metrics.json").read_text())["seeds"]
    else:
        shutil.copyfile(model, WEIGHTS / "synthetic.safetensors")
        scores = measure(WEIGHTS / "synthetic.safetensors")
    for seed, s in scores.items():
        print(seed, {k: round(v, 4) for k, v in s.items()}, flush=True)
    stages = [stage_record(r) for r in args.run]
    record = {"options": CARD_OPTIONS, "size": list(SIZE), "seeds": scores, "stages": stages}
    atomic_write(WEIGHTS / "synthetic_metrics.json", json.dumps(record, indent=1))
    size_mb = (WEIGHTS / "synthetic.safetensors").stat().st_size / 1e6
    atomic_write(WEIGHTS / "MODEL_CARD.md", card(stages, scores, size_mb))


if __name__ == "__main__":
    main()
