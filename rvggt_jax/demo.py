"""A built-in default run: a procedurally rendered sequence through a tiny random model."""

import time

import numpy as np


def synthetic_sequence(t=12, h=56, w=70, seed=0):
    """[t, h, w, 3] float32 frames of a textured plane seen by a sliding camera."""
    rng = np.random.default_rng(seed)
    texture = rng.uniform(0, 1, (h * 2, w * 3, 3)).astype(np.float32)
    yy, xx = np.mgrid[0:h * 2, 0:w * 3]
    texture *= (0.6 + 0.4 * ((yy // 7 + xx // 7) % 2))[..., None]
    frames = []
    for i in range(t):
        dx = int(i * (w * 2 - 1) / max(t - 1, 1))
        frames.append(texture[h // 2:h // 2 + h, dx:dx + w])
    return np.stack(frames).astype(np.float32)


def run_demo(out_dir=None, frames=12) -> dict:
    import jax

    import rvggt_jax
    from rvggt_jax.testing import small_model

    print("rvggt demo: random weights, so the geometry is NOT meaningful; this only shows the pipeline runs.")
    cfg, params = small_model()
    video = synthetic_sequence(frames)
    t0 = time.perf_counter()
    state, out = rvggt_jax.stream(params, video, cfg=cfg)
    jax.block_until_ready(out)
    dt = time.perf_counter() - t0
    pose = np.asarray(out["pose_enc"])
    print(f"streamed {len(video)} frames of {video.shape[1]}x{video.shape[2]} in {dt:.2f} s (including compile)")
    print(f"state: {int(state.num_frames)} frames cached in {state.capacity} slots")
    print(f"depth range {float(out['depth'].min()):.3f}..{float(out['depth'].max()):.3f}; "
          f"last pose_enc {np.round(pose[-1], 3).tolist()}")
    result = {k: np.asarray(v) for k, v in out.items()}
    if out_dir is not None:
        import os
        from pathlib import Path

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / "outputs.partial.npz"
        np.savez(tmp, frames=video, **result)
        os.replace(tmp, out_dir / "outputs.npz")
        print(f"wrote {out_dir / 'outputs.npz'}")
    return result
