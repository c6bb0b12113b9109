"""A synthetic scene with exact ground truth, written in the datasets' own layouts.

A camera moves inside a textured box room; every pixel's z-depth and the camera poses
are known analytically. Used by the end-to-end test of the evaluation harness (and
handy for checking a new machine): nothing here depends on a model.
"""

from pathlib import Path

import cv2
import numpy as np

ROOM_MIN = np.array([-2.0, -1.5, -2.0])
ROOM_MAX = np.array([2.0, 1.5, 4.0])
K_7SCENES = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])


def camera_path(n: int) -> np.ndarray:
    """[n, 4, 4] camera-to-world poses (OpenCV axes): a curved sideways pan with a yaw
    (not a straight line, so a Sim(3) alignment is well posed)."""
    poses = []
    for i in range(n):
        a = 0.15 * np.sin(i / max(n - 1, 1) * np.pi)
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        m = np.eye(4)
        m[:3, :3] = rot
        s = i / max(n - 1, 1)
        m[:3, 3] = [0.6 * s - 0.3, 0.1 * np.sin(np.pi * s), 0.2 * s * s]
        poses.append(m)
    return np.stack(poses)


def render(
    c2w: np.ndarray, k: np.ndarray = K_7SCENES, size: tuple[int, int] = (480, 640)
) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 [H, W, 3], z-depth float [H, W]) of the room from camera c2w."""
    h, w = size
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, float)], -1)
    d = rays @ c2w[:3, :3].T  # world directions; camera z = 1 so t is the z-depth
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(d > 0, (ROOM_MAX - o) / d, (ROOM_MIN - o) / d)
    t = np.min(np.where(np.isfinite(t_hi) & (t_hi > 0), t_hi, np.inf), axis=-1)
    hit = o + d * t[..., None]
    axis = np.argmin(np.where(np.isfinite(t_hi) & (t_hi > 0), t_hi, np.inf), axis=-1)
    # Texture: a per-face checkerboard with a smooth colour ramp (enough for features).
    coords = hit * 4.0
    check = (np.floor(coords[..., 0]) + np.floor(coords[..., 1]) + np.floor(coords[..., 2])) % 2
    base = np.stack([0.3 + 0.5 * (axis == 0), 0.3 + 0.5 * (axis == 1), 0.3 + 0.5 * (axis == 2)], -1)
    shade = 0.6 + 0.4 * check[..., None]
    ramp = 0.15 * np.sin(hit[..., [1, 2, 0]] * 2.0)
    rgb = np.clip((base * shade + ramp) * 255, 0, 255).astype(np.uint8)
    return rgb, t


def write_7scenes(root: str | Path, n: int = 6, scene: str = "synthroom") -> None:
    """root/<scene>/{TestSplit.txt, seq-01/frame-XXXXXX.{color.png, depth.png, pose.txt}}."""
    folder = Path(root) / scene / "seq-01"
    folder.mkdir(parents=True, exist_ok=True)
    (Path(root) / scene / "TestSplit.txt").write_text("sequence1\n")
    for i, c2w in enumerate(camera_path(n)):
        rgb, depth = render(c2w)
        cv2.imwrite(str(folder / f"frame-{i:06d}.color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / f"frame-{i:06d}.depth.png"), np.round(depth * 1000).astype(np.uint16))
        np.savetxt(folder / f"frame-{i:06d}.pose.txt", c2w)
    return Path(root)


def write_bonn(root: str | Path, n: int = 4, seq: str = "balloon2") -> None:
    """root/rgbd_bonn_dataset/rgbd_bonn_<seq>/{rgb_n, depth_n}/*.png (depth x 5000)."""
    folder = Path(root) / "rgbd_bonn_dataset" / f"rgbd_bonn_{seq}"
    (folder / f"rgb_{n}").mkdir(parents=True, exist_ok=True)
    (folder / f"depth_{n}").mkdir(parents=True, exist_ok=True)
    for i, c2w in enumerate(camera_path(n)):
        rgb, depth = render(c2w)
        cv2.imwrite(str(folder / f"rgb_{n}" / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / f"depth_{n}" / f"{i:06d}.png"), np.round(depth * 5000).astype(np.uint16))
    return Path(root)


def write_tum(root: str | Path, n: int = 6, seq: str = "rgbd_dataset_freiburg3_synth") -> None:
    """root/<seq>/{rgb.txt, groundtruth.txt, rgb/*.png} (raw TUM layout)."""
    from rvggt_jax.pose import rotation_to_quaternion_wxyz

    folder = Path(root) / seq
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    rgb_lines, gt_lines = ["# timestamp filename"], ["# timestamp tx ty tz qx qy qz qw"]
    for i, c2w in enumerate(camera_path(n)):
        ts = 1000.0 + i / 30.0
        rgb, _ = render(c2w)
        cv2.imwrite(str(folder / "rgb" / f"{ts:.6f}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        rgb_lines.append(f"{ts:.6f} rgb/{ts:.6f}.png")
        w, x, y, z = rotation_to_quaternion_wxyz(c2w[:3, :3])
        t = c2w[:3, 3]
        gt_lines.append(f"{ts + 0.001:.6f} {t[0]} {t[1]} {t[2]} {x} {y} {z} {w}")
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return Path(root)
