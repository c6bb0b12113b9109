"""How well a model reconstructs procedural rooms: streamed as `rvggt reconstruct` streams,
scored against the renderer's exact ground truth.

The scores are the ones the model card and the held-out checks use:
  depth: per-frame median-scaled AbsRel and delta < 1.25 (each frame's prediction times
    median(true) / median(pred)), averaged over frames;
  pose: the Sim(3) (Umeyama) ATE of the camera centres, as a fraction of the true centres'
    RMS spread about their mean, and the RPE (translation, same units; rotation, degrees)
    between consecutive frames after the same alignment.
"""

import dataclasses

import jax
import numpy as np

from rvggt_jax import pose
from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.data import scenes
from rvggt_jax.driver import stream_all
from rvggt_jax.eval.pose_metrics import umeyama_sim3
from rvggt_jax.retrieval import RetrievalConfig

VALIDATION_SEEDS = (900_001, 900_002, 900_003, 900_004)  # disjoint from any SceneDataset seed < 900


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """A validation sequence: a room (seed) walked by a camera path."""

    seed: int
    frames: int = 48
    path: str = "loop"
    laps: float = 2.0


def depth_scores(pred: np.ndarray, true: np.ndarray) -> dict:
    """Median-scaled AbsRel and delta < 1.25, each averaged over frames.
    pred, true: [S, H, W] (true <= 0 or non-finite where unknown)."""
    absrel, delta = [], []
    for p, t in zip(pred, true):
        valid = np.isfinite(t) & (t > 0) & np.isfinite(p) & (p > 0)
        p, t = p[valid].astype(np.float64), t[valid].astype(np.float64)
        p = p * (np.median(t) / np.median(p))
        absrel.append(np.mean(np.abs(p - t) / t))
        delta.append(np.mean(np.maximum(p / t, t / p) < 1.25))
    return {"abs_rel": float(np.mean(absrel)), "delta_1_25": float(np.mean(delta))}


def pose_scores(pred_c2w: np.ndarray, true_c2w: np.ndarray) -> dict:
    """Sim(3)-aligned ATE / RMS spread, RPE translation / RMS spread and RPE rotation (deg).
    pred_c2w, true_c2w: [S, 3 or 4, 4] camera-to-world."""
    pc, tc = pred_c2w[:, :3, 3].astype(np.float64), true_c2w[:, :3, 3].astype(np.float64)
    rot, t, s = umeyama_sim3(pc, tc)
    aligned = s * pc @ rot.T + t
    spread = np.sqrt(np.mean(np.sum((tc - tc.mean(0)) ** 2, -1)))
    ate = np.sqrt(np.mean(np.sum((aligned - tc) ** 2, -1)))
    pr = rot @ pred_c2w[:, :3, :3].astype(np.float64)
    tr = true_c2w[:, :3, :3].astype(np.float64)
    rel_pred = np.einsum("sji,sjk->sik", pr[:-1], pr[1:])  # R_i^T R_{i+1}
    rel_true = np.einsum("sji,sjk->sik", tr[:-1], tr[1:])
    err = np.einsum("sji,sjk->sik", rel_true, rel_pred)
    angle = pose.rotation_angle_deg(err)
    step_err = np.linalg.norm(np.diff(aligned, axis=0) - np.diff(tc, axis=0), axis=-1)
    return {
        "ate": float(ate / spread),
        "rpe_trans": float(np.sqrt(np.mean(step_err**2)) / spread),
        "rpe_rot_deg": float(np.sqrt(np.mean(angle**2))),
    }


def predicted_c2w(pose_enc: np.ndarray) -> np.ndarray:
    """[S, 9] pose encodings -> [S, 3, 4] camera-to-world."""
    return np.asarray(pose.camera_to_world(pose.extrinsics(jax.numpy.asarray(pose_enc))))


def stream_options(policy: str = "segment", top_k: int = 47) -> StreamOptions:
    return StreamOptions(retrieval=RetrievalConfig(policy=policy, top_k=top_k))


def score_loop(
    params, cfg: ModelConfig, size: tuple[int, int], spec: LoopSpec, options: StreamOptions | None = None
) -> dict:
    """Renders `spec` at `size` (H, W), streams it (every frame kept: capacity = frames)
    and returns its depth and pose scores."""
    seq = scenes.sequence(spec.seed, spec.frames, size, path=spec.path, laps=spec.laps)
    frames = seq.images.astype(np.float32) / 255.0
    _, out = stream_all(params, iter(frames), cfg=cfg, options=options or stream_options(), capacity=spec.frames)
    scores = depth_scores(out["depth"][..., 0], seq.depth)
    scores.update(pose_scores(predicted_c2w(out["pose_enc"]), seq.c2w))
    return scores


def mean_scores(rows: list[dict]) -> dict:
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def reads_its_input(d: dict) -> bool:
    """`experiments.diagnose_model`'s diagnosis `d` says the model reads its input: its
    depth beats its own mean map by 5 %, and its maps and cameras spread over frames by
    more than a quarter of the truth's. The collapsed models scored their mean map's
    AbsRel to 1 % with spreads of 0.005-0.10; a random init spreads 0.6-1.0 (BENCHMARKS.md,
    "The trained model, retrained")."""
    return (
        d["depth_abs_rel"] < 0.95 * d["mean_map_abs_rel"]
        and d["depth_spread_ratio"] > 0.25
        and d["translation_spread_ratio"] > 0.25
    )
