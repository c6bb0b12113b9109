"""Video-depth metrics of the official evaluation (`eval/video_depth/tools.depth_evaluation`).

All frames of a sequence are one pixel set. Valid pixels: 0 < gt < max_depth. One
alignment per sequence: "scale" (what the published runs report: 10 IRLS steps of the
L1 scale, from mean(gt)/mean(pred)), "scale&shift" (Adam on the summed L1 error, lr
1e-4, up to 1000 steps, stop when the loss changes by < 1e-6, from median ratio and 0:
done with optax), or "metric" (none). The aligned prediction is float32 (the official
0-d float64 scale times a float32 map stays float32 in torch).
"""

import math

import numpy as np

METRIC_NAMES = ("Abs Rel", "Sq Rel", "RMSE", "Log RMSE", "δ < 1.", "δ < 1.25", "δ < 1.25^2", "δ < 1.25^3")


def torch_float32_sum(x: np.ndarray, vec: int = 8) -> np.float32:
    """A float32 sum in the order of torch's CPU reduction (`cascade_sum`: 4 interleaved
    vector accumulators of `vec` lanes, cascaded every 2^max(4, ceil(log2 n)/4) rows).

    Why: the official IRLS scale weights pixels by 1/(|residual| + 1e-8), so on data
    where some residuals vanish it amplifies a 1-ulp change of its float32 starting mean
    into a 1e-4 change of the metrics. Reproducing torch's summation order keeps the
    metrics on the official values.
    """
    x = np.asarray(x, np.float32).ravel()
    n, f32 = len(x), np.float32
    vec_numel = n // vec
    vecs = x[: vec_numel * vec].reshape(vec_numel, vec)
    ilp, num_levels = 4, 4
    size_ilp = vec_numel // ilp
    level_power = max(4, (math.ceil(math.log2(size_ilp)) if size_ilp > 1 else 0) // num_levels)
    level_step, level_mask = 1 << level_power, (1 << level_power) - 1
    acc = np.zeros((num_levels, ilp, vec), f32)
    i = 0
    while i + level_step <= size_ilp:
        for _ in range(level_step):
            acc[0] += vecs[i * ilp : (i + 1) * ilp]
            i += 1
        for j in range(1, num_levels):
            acc[j] += acc[j - 1]
            acc[j - 1] = 0
            if i & (level_mask << (j * level_power)):
                break
    while i < size_ilp:
        acc[0] += vecs[i * ilp : (i + 1) * ilp]
        i += 1
    for j in range(1, num_levels):
        acc[0] += acc[j]
    part = acc[0]
    for t in range(size_ilp * ilp, vec_numel):
        part[0] += vecs[t]
    for k in range(1, ilp):
        part[0] += part[k]
    total = f32(0)
    for k in range(vec_numel * vec, n):
        total = f32(total + x[k])
    for k in range(vec):
        total = f32(total + part[0][k])
    return total


def scale_irls(pred: np.ndarray, gt: np.ndarray, iters: int = 10) -> float:
    """The official L1 scale: mean ratio start, then reweighted least squares, with the
    official dtypes (float32 prediction products, float64 weights and sums)."""
    pred = np.asarray(pred, np.float32)
    mean_pred = torch_float32_sum(pred) / np.float32(len(pred))
    s = np.mean(gt) / np.float64(mean_pred)
    for _ in range(iters):
        residual = (np.float32(s) * pred).astype(np.float32) - gt
        w = 1.0 / (np.abs(residual) + 1e-8)
        s = np.sum((w * pred) * gt) / np.sum(w * (pred * pred))
    return max(s, 1e-3)


def scale_shift_adam(
    pred: np.ndarray, gt: np.ndarray, lr: float = 1e-4, max_iters: int = 1000, tol: float = 1e-6
) -> tuple[float, float]:
    """min_{s,t} sum |s pred + t - gt| with Adam, as the official `absolute_value_scaling2`."""
    import jax
    import jax.numpy as jnp
    import optax

    p = jnp.asarray(pred, jnp.float32)
    g = jnp.asarray(gt, jnp.float32)
    params = jnp.asarray([np.median(gt) / np.median(pred), 0.0], jnp.float32)
    opt = optax.adam(lr)
    state = opt.init(params)

    def loss_fn(x):
        return jnp.sum(jnp.abs(x[0] * p + x[1] - g))

    @jax.jit
    def update(x, st):
        loss, grad = jax.value_and_grad(loss_fn)(x)
        upd, st = opt.update(grad, st, x)
        return optax.apply_updates(x, upd), st, loss

    prev = None
    for _ in range(max_iters):
        params, state, loss = update(params, state)
        loss = float(loss)
        if prev is not None and abs(prev - loss) < tol:
            break
        prev = loss
    return float(params[0]), float(params[1])


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, max_depth: float = 70.0, align: str = "scale", post_clip_max: float | None = None
) -> dict:
    """Metrics of one sequence.

    Args:
      pred: [T, H, W] predicted depth (same size as gt).
      gt: [T, H, W] GT depth; values <= 0 are invalid.
      max_depth: GT cap (70 for Bonn and Sintel, 80 for KITTI).
      align: "scale", "scale&shift" or "metric".
      post_clip_max: clamp the aligned prediction (70 for Sintel).
    Returns:
      dict of METRIC_NAMES and valid_pixels.
    """
    pred = np.asarray(pred, np.float32)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ")
    mask = (gt > 0) & (gt < max_depth) if max_depth is not None else gt > 0
    p, g = pred[mask], gt[mask]
    if align == "scale":
        p = (np.float32(scale_irls(p, g)) * p).astype(np.float32)
    elif align == "scale&shift":
        s, t = scale_shift_adam(p, g)
        p = (np.float32(s) * p + np.float32(t)).astype(np.float32)
    elif align != "metric":
        raise ValueError(f"unknown alignment {align!r}")
    if post_clip_max is not None:
        p = np.minimum(p, np.float32(post_clip_max))
    diff = p.astype(np.float64) - g
    out = {
        "Abs Rel": float(np.mean(np.abs(diff) / g)),
        "Sq Rel": float(np.mean(diff**2 / g)),
        "RMSE": float(np.sqrt(np.mean(diff**2))),
    }
    p = np.maximum(p, np.float32(1e-5))
    out["Log RMSE"] = float(np.sqrt(np.mean((np.log(p).astype(np.float64) - np.log(g)) ** 2)))
    ratio = np.maximum(p / g, g / p)
    for name, thr in (("δ < 1.", 1.0), ("δ < 1.25", 1.25), ("δ < 1.25^2", 1.25**2), ("δ < 1.25^3", 1.25**3)):
        out[name] = float(np.mean(ratio < thr))
    out["valid_pixels"] = float(mask.sum())
    return out


def pooled(per_sequence: list[dict]) -> dict:
    """Across sequences: each metric averaged with weights = valid pixels (official)."""
    w = np.asarray([r["valid_pixels"] for r in per_sequence])
    return {k: float(np.average([r[k] for r in per_sequence], weights=w)) for k in METRIC_NAMES} | {
        "valid_pixels": float(w.sum())
    }
