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
from experiments.diagnose_model import diagnose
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


def command_of(stage: dict, previous: str | None) -> str:
    """The `rvggt train` command that reproduces a stage, from the settings its export
    recorded (a later stage starts from the previous stage's export)."""
    t, d = stage["train"], stage["data"]
    parts = [f"rvggt train --out runs/{stage['run']}"]
    if previous:
        parts.append(f"--weights runs/{previous}/model.safetensors")
    parts.append(f"--config synthetic --steps {t['steps']} --frames {d['frames']} --batch {t['batch']}")
    parts.append(f"--lr {t['lr']} --warmup {t['warmup']} --seed {t['seed']} --max-stride {d.get('max_stride', 4)}")
    if "max_turn" in d:
        parts.append(f"--max-turn {d['max_turn']:g}")
    if list(d["size"]) != list(SIZE):
        parts.append(f"--size {d['size'][0]}x{d['size'][1]}")
    parts.append("--checkpoint-every 100 --export-dtype float16")
    return " \\\n  ".join(parts)


def card(stages: list[dict], scores: dict, diagnosis: dict, size_mb: float) -> str:
    mean = validate.mean_scores(list(scores.values()))
    reads = validate.reads_its_input(diagnosis)
    verdict = (
        "It reads its input: its depth maps and cameras follow the frames (below)."
        if reads
        else "**It does not read its input: it draws nearly one depth map and one pose for every frame** (below)."
    )
    lines = [
        "# The synthetic model (`--weights synthetic`)",
        "",
        "**Not the official StreamVGGT model.** A 3.8M-parameter StreamVGGT-shaped network (the `synthetic`",
        "preset: width 128, 4 aggregator blocks, 84x112 frames) trained from scratch on this machine on the",
        "procedural rooms of `rvggt_jax.data.scenes`, meant to let the tool reconstruct something real without",
        f"the official checkpoint. {verdict}",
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
            f"{t['weight_decay']}, clip {t['clip_norm']}, seed {t['seed']}, max stride {d.get('max_stride', 4)}, "
            f"max turn {d.get('max_turn', 'unbounded')}; {s['wall_hours']:.2f} h; mean loss of the last 10 logged "
            f"steps {s['final_loss']:.3f}.",
            "",
        ]
    lines += ["Commands (each resumes if stopped; a later stage starts from the one before):", "", "```"]
    previous = None
    for s in stages:
        lines.append(command_of(s, previous))
        previous = s["run"]
    lines += [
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
    dg, last = diagnosis, stages[-1]["data"]
    lines += [
        "",
        "Measured by `python -m experiments.ship_model` (the numbers in `synthetic_metrics.json`).",
        "",
        "## Does it read its input?",
        "",
        "`python -m experiments.diagnose_model --weights synthetic`, on 8-frame clips of the validation rooms",
        "(the clip form): a model that ignores its input scores about its own mean map, with spreads near 0.",
        "",
        "| depth AbsRel | its mean map's | mean true map's | depth spread / truth's | translation spread / truth's |",
        "|---:|---:|---:|---:|---:|",
        f"| {dg['depth_abs_rel']:.3f} | {dg['mean_map_abs_rel']:.3f} | {dg['mean_truth_abs_rel']:.3f} | "
        f"{dg['depth_spread_ratio']:.3f} | {dg['translation_spread_ratio']:.3f} |",
        "",
        "## What it does not do",
        "",
        f"- It has seen only rendered box rooms at 84x112, clips of {last['frames']} frames and walks that turn up to",
        f"  {last.get('max_turn', 180):g} degrees within a clip: longer histories, faster turns and real images are",
        "  outside its training.",
        "- Its pose is the weak part: see the ATE above against a still camera's (about 1.0 of the spread).",
        "  Its camera head does not follow the motion between frames (correlation with the true turn",
        "  about 0; `python -m experiments.diagnose_model --weights synthetic --pose-clips 600`).",
        "- The wall times were taken with other work (tests, benchmarks) sharing the 2 cores.",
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
        saved = json.loads((WEIGHTS / "synthetic_metrics.json").read_text())
        scores, diagnosis = saved["seeds"], saved["diagnosis"]
    else:
        scores = measure(model)  # measured before anything in the package is replaced
        diagnosis = {**diagnose(str(model), frames=8), "weights": "synthetic"}
        shutil.copyfile(model, WEIGHTS / "synthetic.safetensors")
    for seed, s in scores.items():
        print(seed, {k: round(v, 4) for k, v in s.items()}, flush=True)
    stages = [stage_record(r) for r in args.run]
    record = {"options": CARD_OPTIONS, "size": list(SIZE), "seeds": scores, "diagnosis": diagnosis, "stages": stages}
    atomic_write(WEIGHTS / "synthetic_metrics.json", json.dumps(record, indent=1))
    size_mb = (WEIGHTS / "synthetic.safetensors").stat().st_size / 1e6
    atomic_write(WEIGHTS / "MODEL_CARD.md", card(stages, scores, diagnosis, size_mb))


if __name__ == "__main__":
    main()
