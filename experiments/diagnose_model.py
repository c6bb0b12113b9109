"""Does a model read its input? Scores a model against what a model that ignores its
input would score, on the validation rooms (`training.validate.VALIDATION_SEEDS`).

  python -m experiments.diagnose_model --weights synthetic [--weights runs/x/model.safetensors]

Per model, on clips of `--frames` frames cut from each validation loop (the training
clip form, frame-causal):
  depth_abs_rel          median-scaled AbsRel of its depth maps against their truth;
  mean_map_abs_rel       the same for the mean of its own maps, given to every frame
                         (what it would score if it drew one map whatever the input);
  mean_truth_abs_rel     the same for the mean true map (the best input-blind map);
  depth_spread_ratio     per-pixel spread of its maps over frames / the truth's;
  translation_spread_ratio  spread of its camera translations over frames / the truth's;
  camera_token_variation  how much the last layer's camera token differs between frames,
                         relative to its size (a random-init model: about 0.03);
  patch_token_variation  the same for the patch tokens (random init: about 0.2).
A model that learned geometry scores below both mean-map baselines with spread ratios
near 1; one that learned the average room scores about the mean maps with ratios near 0.
"""

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rvggt_jax
from rvggt_jax.data import scenes
from rvggt_jax.files import atomic_write
from rvggt_jax.presets import PRESETS
from rvggt_jax.training import clip as clip_form
from rvggt_jax.training import validate

SIZE = PRESETS["synthetic"][1]


def _abs_rel(pred: np.ndarray, true: np.ndarray) -> float:
    return validate.depth_scores(pred[None], true[None])["abs_rel"]


def _variation(tokens: np.ndarray) -> float:
    """Mean distance of each frame's tokens from the frames' mean, over the mean's size."""
    mean = tokens.mean(0)
    return float(np.linalg.norm(tokens - mean, axis=-1).mean() / np.linalg.norm(mean, axis=-1).mean())


def _relative_spread(t: np.ndarray) -> float:
    """Spread over frames of translations t [S, 3], over their mean length."""
    return float(np.linalg.norm(t - t.mean(0), axis=-1).mean() / max(np.linalg.norm(t, axis=-1).mean(), 1e-12))


def diagnose(weights: str, frames: int, seeds: tuple[int, ...] = validate.VALIDATION_SEEDS) -> dict:
    cfg, params = rvggt_jax.load(weights)
    forward = jax.jit(lambda p, x: clip_form.forward_clip(p, x, cfg=cfg))
    tokens_of = jax.jit(lambda p, x: clip_form.clip_tokens(p, x, cfg=cfg)[1])
    preds, truths, t_pred, t_true, cam_var, patch_var = [], [], [], [], [], []
    for seed in seeds:
        spec = validate.LoopSpec(seed)
        seq = scenes.sequence(seed, spec.frames, SIZE, spec.path, spec.laps)
        for start in range(0, spec.frames - frames + 1, frames):
            idx = np.arange(start, start + frames)
            x = jnp.asarray(seq.images[idx], jnp.float32) / 255.0
            out = forward(params, x)
            preds += list(np.asarray(out.depth[..., 0]))
            truths += list(seq.depth[idx])
            t_pred.append(np.asarray(out.pose_enc[1:, :3]))  # frame 0's is the reference
            rel = np.linalg.inv(seq.c2w[idx[0]]) @ seq.c2w[idx]
            t_true.append(np.linalg.inv(rel)[1:, :3, 3])
            tokens = np.asarray(tokens_of(params, x))
            cam_var.append(_variation(tokens[1:, 0]))
            patch_var.append(_variation(tokens[1:, 1 + cfg.num_register_tokens :]))
    P, T = np.stack(preds), np.stack(truths)
    valid = T > 0
    spread = lambda a: float(np.mean(np.where(valid, a, np.nan).std(0)[valid.all(0)] / np.nanmean(a)))  # noqa: E731
    # Translations are known up to the clip's scale: each clip's spread over its frames
    # relative to its own mean size, predicted over true.
    t_ratio = np.mean([_relative_spread(p) / _relative_spread(t) for p, t in zip(t_pred, t_true)])
    return {
        "weights": weights,
        "frames_scored": len(P),
        "depth_abs_rel": float(np.mean([_abs_rel(P[i], T[i]) for i in range(len(P))])),
        "mean_map_abs_rel": float(np.mean([_abs_rel(P.mean(0), T[i]) for i in range(len(P))])),
        "mean_truth_abs_rel": float(np.mean([_abs_rel(np.where(valid, T, 0).mean(0), T[i]) for i in range(len(P))])),
        "depth_spread_ratio": spread(P) / spread(T),
        "translation_spread_ratio": float(t_ratio),
        "camera_token_variation": float(np.mean(cam_var)),
        "patch_token_variation": float(np.mean(patch_var)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", action="append", required=True, help="a model (repeatable)")
    ap.add_argument("--frames", type=int, default=8, help="frames per clip (default 8)")
    ap.add_argument("--out", type=Path, help="write the results here as JSON")
    args = ap.parse_args()
    results = [diagnose(w, args.frames) for w in args.weights]
    for r in results:
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}))
    if args.out:
        atomic_write(args.out, json.dumps(results, indent=1) + "\n")  # never a half-written file


if __name__ == "__main__":
    main()
