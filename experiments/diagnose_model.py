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

With `--pose-clips N` (`pose_reading`), whether its camera head reads the motion between
frames, on N training-style clips (runs of neighbours, `--pose-frames` frames, within
`--pose-max-turn` degrees) of rooms no run trains on:
  corr_*                 correlation over the frames after the first of its pose encoding
                         with the truth's, per component (yaw_q = the quaternion's y,
                         the turn about the vertical; tx, tz); 0 is a head that ignores
                         the motion;
  error_{model,identity} mean |error| of its translation + quaternion against a head that
                         says "no motion" for every frame;
  corr_yaw_points        correlation with the true yaw of the yaw its point map implies
                         (a Sim(3) fit of its depth, unprojected, onto its world points):
                         whether the point head reads the motion where the camera head
                         does not;
  probe_corr_*           held-out correlation of a ridge regression from the last layer's
                         camera token to the truth (fitted on three quarters of the rooms,
                         scored on the others):
                         whether the aggregator's token holds the motion at all, whatever
                         the head does with it.
"""

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rvggt_jax
from rvggt_jax.arguments import exact_size
from rvggt_jax.data import scenes
from rvggt_jax.errors import UserError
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


POSE_COMPONENTS = {"tx": 0, "tz": 2, "yaw_q": 4}  # indices into the 9-d pose encoding


def _ridge_held_out_corr(x: np.ndarray, y: np.ndarray, held_out: np.ndarray) -> float:
    """Best held-out correlation over a few ridge strengths: x [N, D] features, y [N]
    targets; rows where held_out (bool [N]) is False fit the regression, the others score it."""
    fit = ~held_out
    x = (x - x[fit].mean(0)) / (x[fit].std(0) + 1e-6)
    best = -1.0
    for lam in (1.0, 10.0, 100.0, 1000.0):
        a = x[fit]
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y[fit] - y[fit].mean()))
        best = max(best, float(np.corrcoef(x[held_out] @ w, y[held_out])[0, 1]))
    return best


def _points_rotation(depth, world_points, k: np.ndarray) -> np.ndarray:
    """float64 [3, 3]: the rotation of the Sim(3) fit of a frame's depth [H, W], unprojected
    through K [3, 3], onto its world points [H, W, 3] (frame 0's camera): the turn from
    this frame's camera to frame 0's that its point map implies."""
    from rvggt_jax.eval.pose_metrics import umeyama_sim3

    d = np.asarray(depth, np.float64)
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * d, (v - k[1, 2]) / k[1, 1] * d, d], -1)
    rot, _, _ = umeyama_sim3(cam.reshape(-1, 3), np.asarray(world_points, np.float64).reshape(-1, 3))
    return rot


def _yaw_deg(rot: np.ndarray) -> float:
    """The turn about the camera's vertical axis (degrees) of a camera-to-camera rotation [3, 3]."""
    return float(np.degrees(np.arctan2(rot[0, 2], rot[2, 2])))


def pose_clips(count: int, frames: int = 2, max_turn: float = 45.0, size: tuple[int, int] = SIZE, seed: int = 5151):
    """`count` training-style clips (runs of neighbours, unshuffled) of `frames` frames of
    `size` (H, W) within `max_turn` degrees, from rooms no run trains on (seed), each with
    the index of its room: [(Clip, room)]. Rendered once, scored for every model."""
    from rvggt_jax.data.clips import ClipCut, SceneDataset

    ds = SceneDataset(seed, frames, size, cut=ClipCut(max_stride=3, max_turn=max_turn, shuffled=0.0))
    return [(ds.clip(i), ds.sequence_of(i)) for i in range(count)]


def pose_reading(weights: str, clips) -> dict:
    """Does the camera head, and the token it reads, follow the motion between frames?
    (The module docstring's `--pose-clips` measures, on `pose_clips`' clips.)"""
    from rvggt_jax.training.losses import normalise_clip

    cfg, params = rvggt_jax.load(weights)
    forward = jax.jit(lambda p, x: clip_form.forward_clip(p, x, cfg=cfg))
    tokens_of = jax.jit(lambda p, x: clip_form.clip_tokens(p, x, cfg=cfg)[1])
    pred, true, token, room, yaw_points, yaw_true = [], [], [], [], [], []
    for c, r in clips:
        x = jnp.asarray(c.images, jnp.float32) / 255.0
        out = forward(params, x)
        pred.append(np.asarray(out.pose_enc[1:]))  # frame 0's is the reference
        for i in range(1, len(x)):
            yaw_points.append(_yaw_deg(_points_rotation(out.depth[i, ..., 0], out.world_points[i], c.intrinsics[i])))
            yaw_true.append(_yaw_deg((np.linalg.inv(c.c2w[0]) @ c.c2w[i])[:3, :3]))
        targets = normalise_clip(jnp.asarray(c.depth), jnp.asarray(c.c2w), jnp.asarray(c.intrinsics))
        true.append(np.asarray(targets.pose_enc[1:]))
        token.append(np.asarray(tokens_of(params, x))[1:, 0])
        room.append(np.full(len(x) - 1, r))
    P, T, X = np.concatenate(pred), np.concatenate(true), np.concatenate(token)  # [N, 9], [N, 9], [N, 2C]
    identity = np.zeros_like(T)
    identity[:, 6] = 1.0  # quaternion xyzw of no turn
    err = lambda p: float(np.abs(p[:, :7] - T[:, :7]).mean())  # noqa: E731
    out = {"weights": weights, "pose_frames_scored": len(T)}
    out |= {f"corr_{n}": float(np.corrcoef(P[:, j], T[:, j])[0, 1]) for n, j in POSE_COMPONENTS.items()}
    out |= {"error_model": err(P), "error_identity": err(identity)}
    out["corr_yaw_points"] = float(np.corrcoef(yaw_points, yaw_true)[0, 1])
    held_out = np.concatenate(room) % 4 == 3  # a quarter of the rooms: no room on both sides
    out |= {f"probe_corr_{n}": _ridge_held_out_corr(X, T[:, j], held_out) for n, j in POSE_COMPONENTS.items()}
    return out


def _size(text: str) -> tuple[int, int]:
    """argparse's reading of HxW: a bad value is argparse's one-line usage error."""
    try:
        return exact_size(text)
    except UserError as e:
        raise argparse.ArgumentTypeError(str(e).replace("--size", "--pose-size")) from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", action="append", required=True, help="a model (repeatable)")
    ap.add_argument("--frames", type=int, default=8, help="frames per clip (default 8)")
    ap.add_argument("--pose-clips", type=int, default=0, help="also `pose_reading` on this many clips (0: skip)")
    ap.add_argument("--pose-frames", type=int, default=2, help="frames per pose clip (default 2)")
    ap.add_argument("--pose-max-turn", type=float, default=45.0, help="degrees a pose clip may turn (default 45)")
    ap.add_argument("--pose-size", type=_size, default=SIZE, help="HxW of the pose frames (default: the preset's)")
    ap.add_argument("--out", type=Path, help="write the results here as JSON")
    args = ap.parse_args()
    results = [diagnose(w, args.frames) for w in args.weights]
    if args.pose_clips:
        clips = pose_clips(args.pose_clips, args.pose_frames, args.pose_max_turn, args.pose_size)
        results += [pose_reading(w, clips) for w in args.weights]
    for r in results:
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}))
    if args.out:
        atomic_write(args.out, json.dumps(results, indent=1) + "\n")  # never a half-written file


if __name__ == "__main__":
    main()
