"""Models side by side on the validation rooms' loops, streamed as `rvggt reconstruct`
streams: depth AbsRel and delta < 1.25, Sim(3) ATE and RPE rotation, averaged over rooms.

    python -m experiments.compare_models --weights synthetic --weights runs/mine/model.safetensors \
        --frames 96 --laps 3 --policy segment --top-k 47

Each room of `training.validate.VALIDATION_SEEDS` (or --seeds) is walked as a loop `--laps`
times in `--frames` frames at the synthetic preset's size, and streamed with every frame
kept (`validate.score_loop`). The card's own validation is `--frames 48 --laps 2 --top-k 15`.
"""

import argparse
import json

from rvggt_jax.app.commands import _load_weights
from rvggt_jax.presets import PRESETS
from rvggt_jax.training import validate

COLUMNS = ("abs_rel", "delta_1_25", "ate", "rpe_rot_deg")


def compare(weights: list[str], spec: dict, policies: list[str], top_k: int, seeds: list[int]) -> list[dict]:
    """One row per (model, policy): the mean scores over `seeds`."""
    size = PRESETS["synthetic"][1]
    rows = []
    for w in weights:
        cfg, params = _load_weights(w, None)
        for policy in policies:
            options = validate.stream_options(policy, top_k)
            scores = [validate.score_loop(params, cfg, size, validate.LoopSpec(s, **spec), options) for s in seeds]
            mean = validate.mean_scores(scores)
            rows.append({"weights": w, "policy": policy, **{k: round(mean[k], 3) for k in COLUMNS}})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", action="append", required=True, help="a model (repeatable)")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--laps", type=float, default=2.0)
    ap.add_argument("--policy", action="append", default=None, help="a policy (repeatable; default segment)")
    ap.add_argument("--top-k", type=int, default=15)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(validate.VALIDATION_SEEDS))
    args = ap.parse_args(argv)
    rows = compare(
        args.weights, {"frames": args.frames, "laps": args.laps}, args.policy or ["segment"], args.top_k, args.seeds
    )
    print("| weights | policy | " + " | ".join(COLUMNS) + " |")
    print("|---|---|" + "---:|" * len(COLUMNS))
    for r in rows:
        print(f"| {r['weights']} | {r['policy']} | " + " | ".join(f"{r[k]:.3f}" for k in COLUMNS) + " |")


if __name__ == "__main__":
    main()
