"""`rvggt reconstruct`: frames in, point cloud, cameras and depth maps out.

Frames are decoded lazily and streamed through the jitted scan in fixed-size chunks
(one compile for the chunk shape, one for a shorter last chunk), so memory does not
grow with the input's length; results leave the device once per chunk.
"""

import dataclasses
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rvggt_jax
from rvggt_jax.app import UserError, exports
from rvggt_jax.app.state_io import load_state, save_state
from rvggt_jax.resources import device_memory, host_rss_mib, peak_host_rss_mib
from rvggt_jax.state import init_state


@dataclasses.dataclass(frozen=True)
class OutputSettings:
    """Attributes:
      chunk: frames per jitted scan call.
      conf_percentile: per frame, drop the points below this percentile of confidence.
      voxel: voxel size for downsampling the point cloud (0 = off).
      depth_maps: write depth/ (16-bit PNG + confidence .npy per frame).
    """

    chunk: int = 8
    conf_percentile: float = 50.0
    voxel: float = 0.0
    depth_maps: bool = True


class Progress:
    """One status line on stderr: frames, frames/s, host and device memory."""

    def __init__(self, stream=sys.stderr):
        self.stream, self.t0, self.tty = stream, time.perf_counter(), stream.isatty()

    def update(self, frames, steady_fps):
        used, _ = device_memory()
        dev = f" | device {used / 2**20:.0f} MiB" if used is not None else ""
        fps = f"{steady_fps:.2f} frames/s" if steady_fps else "compiling..."
        line = f"frames {frames} | {fps} | host {host_rss_mib():.0f} MiB{dev}"
        self.stream.write(("\r" + line + "   ") if self.tty else line + "\n")
        self.stream.flush()

    def close(self):
        if self.tty:
            self.stream.write("\n")


def reconstruct(source, cfg, params, out_dir: Path, options: rvggt_jax.StreamOptions, capacity: int,
                settings: OutputSettings = OutputSettings(), save_state_to: Path | None = None,
                resume_from: Path | None = None, settings_record: dict | None = None, log=print) -> dict:
    """Runs the stream over `source` and writes every export into `out_dir`.

    Returns the run record (also written as run.json). Ctrl-C stops after the current
    chunk; everything finished so far is exported.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    kv_dtype = jnp.dtype(options.dtype)
    expect = {"config": cfg.to_dict(), "options": repr(options)}
    frames_iter = iter(source)
    state, skip, meta = None, 0, None
    if resume_from is not None:
        state, meta = load_state(resume_from, cfg, expect)
        skip = int(state.num_frames)
        log(f"resuming after {skip} frames from {resume_from}")
    depth_dir = out_dir / "depth"
    if settings.depth_maps:
        depth_dir.mkdir(exist_ok=True)

    spool = exports.PointSpool(out_dir)
    names, pose_enc, selected, scores = [], [], [], []
    image_hw = tuple(meta["image_hw"]) if meta else None
    progress = Progress()
    timings = {"first_chunk_s": None, "steady_s": 0.0, "steady_frames": 0}
    interrupted = False
    t_start = time.perf_counter()

    def run_chunk(chunk):
        nonlocal state, image_hw
        batch = np.stack([f.image for f in chunk])
        if image_hw is None:
            image_hw = batch.shape[1:3]
        if state is None:
            state = init_state(cfg, image_hw, capacity, kv_dtype)
            nbytes = sum(a.size * a.dtype.itemsize for a in jax.tree.leaves(state))
            size = f"{nbytes / 2**30:.2f} GiB" if nbytes >= 2**30 else f"{nbytes / 2**20:.1f} MiB"
            log(f"stream memory: {capacity} history slots at {image_hw[1]}x{image_hw[0]} in {kv_dtype.name}, "
                f"{size} (set with --capacity)")
        t0 = time.perf_counter()
        state, out = rvggt_jax.stream(params, batch, cfg=cfg, options=options, state=state)
        out = jax.tree.map(np.asarray, out)  # one device-to-host transfer per chunk
        dt = time.perf_counter() - t0
        if timings["first_chunk_s"] is None:
            timings["first_chunk_s"] = dt
        else:
            timings["steady_s"] += dt
            timings["steady_frames"] += len(chunk)
        for j, frame in enumerate(chunk):
            names.append(frame.name)
            pose_enc.append(out["pose_enc"][j])
            selected.append(out["selected"][j])
            scores.append(out["selected_scores"][j])
            conf = out["world_points_conf"][j]
            keep = np.isfinite(conf) & np.isfinite(out["world_points"][j]).all(-1)
            if settings.conf_percentile > 0 and keep.any():
                keep &= conf >= np.percentile(conf[keep], settings.conf_percentile)
            spool.add(out["world_points"][j][keep].astype(np.float32),
                      np.round(frame.image[keep] * 255).astype(np.uint8))
            if settings.depth_maps:
                exports.atomic_write(depth_dir / f"{frame.index:06d}.png", exports.depth_png_bytes(out["depth"][j, ..., 0]))
                exports.atomic_write(depth_dir / f"{frame.index:06d}_conf.npy", exports.npy_bytes(out["depth_conf"][j]))
        fps = timings["steady_frames"] / timings["steady_s"] if timings["steady_s"] else None
        progress.update(len(names) + skip, fps)

    try:
        chunk = []
        for frame in frames_iter:
            if frame.index < skip:
                continue
            chunk.append(frame)
            if len(chunk) == settings.chunk:
                run_chunk(chunk)
                chunk = []
        if chunk:
            run_chunk(chunk)
    except KeyboardInterrupt:
        interrupted = True
        log("\ninterrupted: exporting the frames finished so far")
    finally:
        progress.close()
    try:
        if not names:
            raise UserError("no frames to process" + (f" after the {skip} already in the state" if skip else ""))
        record = _finalize(out_dir, cfg, names, np.stack(pose_enc), np.stack(selected), np.stack(scores), image_hw,
                           spool, settings, skip)
    finally:
        spool.close()
    if save_state_to is not None:
        save_state(save_state_to, state, {**expect, "image_hw": list(image_hw), "capacity": capacity,
                                          "kv_dtype": str(kv_dtype), "frames": int(state.num_frames)})
    _, peak_dev = device_memory()
    record.update({
        "interrupted": interrupted,
        "settings": settings_record or {},
        "versions": {"rvggt_jax": rvggt_jax.__version__, "jax": jax.__version__, "python": platform.python_version()},
        "device": str(jax.devices()[0]),
        "timings": {"total_s": time.perf_counter() - t_start, "first_chunk_s_incl_compile": timings["first_chunk_s"],
                    "steady_frames_per_s": (timings["steady_frames"] / timings["steady_s"]) if timings["steady_s"] else None},
        "peak_memory": {"host_rss_mib": peak_host_rss_mib(),
                        "device_peak_mib": peak_dev / 2**20 if peak_dev is not None else None},
        "state_saved_to": str(save_state_to) if save_state_to else None,
    })
    exports.write_json(out_dir / "run.json", record)
    return record


def _finalize(out_dir, cfg, names, pose_enc, selected, scores, image_hw, spool, settings, first_index):
    from rvggt_jax.pose import camera_to_world, extrinsics, intrinsics

    w2c = np.asarray(extrinsics(jnp.asarray(pose_enc)))
    c2w = np.asarray(camera_to_world(jnp.asarray(w2c)))
    k = np.asarray(intrinsics(jnp.asarray(pose_enc), image_hw))
    frames = [{"frame": first_index + i, "name": n, "image_size_hw": list(image_hw),
               "w2c": w2c[i].tolist(), "c2w": c2w[i].tolist(), "intrinsics": k[i].tolist(),
               "pose_enc": pose_enc[i].tolist()} for i, n in enumerate(names)]
    exports.write_json(out_dir / "cameras.json", {"convention": "OpenCV (x right, y down, z forward); "
                                                  "w2c maps world to camera; world = camera of frame 0",
                                                  "frames": frames})
    exports.atomic_write(out_dir / "trajectory.txt", exports.tum_lines(names, c2w))
    exports.write_json(out_dir / "retrieval.json", {"frames": [
        {"frame": first_index + i, "selected": [int(s) for s in row if s >= 0],
         "scores": [float(v) for s, v in zip(row, sc) if s >= 0]} for i, (row, sc) in enumerate(zip(selected, scores))]})
    xyz, rgb = spool.read()
    xyz, rgb = exports.voxel_downsample(xyz, rgb, settings.voxel)
    exports.atomic_write(out_dir / "points.ply", exports.ply_bytes(xyz, rgb))
    exports.write_colmap(out_dir / "colmap", names, w2c, k, image_hw, xyz, rgb)
    exports.atomic_write(out_dir / "scene.glb", exports.glb_bytes(xyz, rgb, c2w, k, image_hw))
    exports.atomic_write(out_dir / "preview.png", exports.preview_png_bytes(xyz, rgb, c2w, k, image_hw))
    return {"frames": len(names), "first_frame": first_index, "image_size_hw": list(image_hw), "points": int(len(xyz)),
            "depth_png_scale": exports.DEPTH_PNG_SCALE if settings.depth_maps else None}
