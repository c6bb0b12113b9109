"""Evaluation datasets with the official preprocessing (evaluation-protocol sections 1-4).

Every loader yields `Sequence`s; a sequence's frames are read lazily, one at a time.
Per frame: `image` float32 [H, W, 3] in [0, 1] (the model input) and the ground truth of
the task: recon (`pts3d` [H, W, 3] world points, `valid` [H, W], `c2w` [4, 4]), depth
(`depth` [H0, W0] at the GT resolution, <= 0 invalid), pose (`c2w` [4, 4] and
`timestamp`). A wrong root raises `DatasetError` naming the expected layout.
"""

import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

LANCZOS, BICUBIC = Image.Resampling.LANCZOS, Image.Resampling.BICUBIC


class DatasetError(ValueError):
    pass


@dataclass
class Sequence:
    name: str
    num_frames: int
    load: Callable[[int], dict] = field(repr=False)  # frame index -> dict of arrays

    def __iter__(self):
        for i in range(self.num_frames):
            yield self.load(i)


def _need(path: Path, layout: str):
    if not path.exists():
        raise DatasetError(f"{path} not found; expected layout: {layout}")


def _rgb(path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------------------
# 3D reconstruction (7-Scenes, NRGBD): DUSt3R-style crop/resize to 518x392


def _to_colmap(k):
    k = k.copy()
    k[0, 2] += 0.5
    k[1, 2] += 0.5
    return k


def _to_opencv(k):
    k = k.copy()
    k[0, 2] -= 0.5
    k[1, 2] -= 0.5
    return k


def _camera_matrix_of_crop(k, in_res, out_res, scaling=1.0, offset_factor=0.5):
    margins = np.asarray(in_res) * scaling - np.asarray(out_res)
    out = _to_colmap(k)
    out[:2, :] *= scaling
    out[:2, 2] -= offset_factor * margins
    return _to_opencv(out)


def _crop(image: Image.Image, depth, k, bbox):
    left, top, right, bottom = (int(v) for v in bbox)
    k = k.copy()
    k[0, 2] -= left
    k[1, 2] -= top
    return image.crop((left, top, right, bottom)), depth[top:bottom, left:right], k


def crop_resize(
    rgb: np.ndarray, depth: np.ndarray, k: np.ndarray, resolution: tuple[int, int] = (518, 392)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The official `_crop_resize_if_necessary` for landscape frames: crop on the
    principal point, Lanczos rescale (nearest for depth) so that both sides cover the
    target, then a centred crop. Returns (rgb uint8 [H, W, 3], depth [H, W], K)."""
    image = Image.fromarray(rgb)
    w, h = image.size
    cx, cy = np.round(k[:2, 2]).astype(int)
    mx, my = min(cx, w - cx), min(cy, h - cy)
    image, depth, k = _crop(image, depth, k, (cx - mx, cy - my, cx + mx, cy + my))
    res = np.asarray(resolution)
    in_res = np.asarray(image.size)
    scale = max(res / in_res) + 1e-8
    out_res = np.floor(in_res * scale).astype(int)
    image = image.resize(tuple(int(v) for v in out_res), resample=LANCZOS if scale < 1 else BICUBIC)
    depth = cv2.resize(depth, tuple(int(v) for v in out_res), fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    k = _camera_matrix_of_crop(k, in_res, out_res, scaling=scale)
    k2 = _camera_matrix_of_crop(k, image.size, res, offset_factor=0.5)
    left, top = np.int32(np.round(k[:2, 2] - k2[:2, 2]))
    image, depth, k = _crop(image, depth, k, (left, top, left + res[0], top + res[1]))
    return np.asarray(image), depth, k


def unproject(depth: np.ndarray, k: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """World points [H, W, 3] and validity of a depth map (u, v integer pixel indices)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = depth.astype(np.float32)
    cam = np.stack([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z], -1)
    world = cam @ c2w[:3, :3].T.astype(np.float32) + c2w[:3, 3].astype(np.float32)
    valid = (z > 0) & np.isfinite(world).all(-1)
    return world.astype(np.float32), valid


def _recon_frame(rgb, depth, k, c2w, resolution):
    rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0])) if rgb.shape[:2] != depth.shape else rgb
    img, depth, k = crop_resize(rgb, depth, k.astype(np.float32), resolution)
    pts, valid = unproject(depth, k, c2w)
    return {
        "image": img.astype(np.float32) / 255.0,
        "pts3d": pts,
        "valid": valid,
        "c2w": c2w.astype(np.float32),
        "intrinsics": k,
    }


SEVEN_SCENES_LAYOUT = (
    "<root>/<scene>/TestSplit.txt and <root>/<scene>/seq-XX/frame-XXXXXX."
    "{color.png, depth.png (uint16 mm, 65535 invalid), pose.txt (4x4 c2w)}"
)


def seven_scenes(
    root: str | Path, max_frames: int | None = None, kf_every: int = 2, resolution: tuple[int, int] = (518, 392)
) -> list[Sequence]:
    """7-Scenes test split (18 sequences), every 2nd frame, fixed SimpleRecon intrinsics."""
    root = Path(root)
    _need(root, SEVEN_SCENES_LAYOUT)
    k = np.array([[525, 0, 320], [0, 525, 240], [0, 0, 1]], np.float32)
    seqs = []
    for scene in sorted(p for p in root.iterdir() if p.is_dir()):
        split = scene / "TestSplit.txt"
        _need(split, SEVEN_SCENES_LAYOUT)
        for line in split.read_text().splitlines():
            digits = "".join(ch for ch in line if ch in "0123456789")  # ASCII digits (isdigit() also takes "²")
            if not digits:
                continue
            folder = scene / f"seq-{digits.zfill(2)}"
            _need(folder, SEVEN_SCENES_LAYOUT)
            n = len([f for f in os.listdir(folder) if "color" in f])
            ids = [f"{i:06d}" for i in range(n)][::kf_every][:max_frames]

            def load(i, folder=folder, ids=ids):
                stem = folder / f"frame-{ids[i]}"
                depth = cv2.imread(str(stem) + ".depth.png", cv2.IMREAD_UNCHANGED)
                if depth is None:
                    raise DatasetError(f"cannot read {stem}.depth.png")
                depth = depth.copy()
                depth[depth == 65535] = 0
                depth = np.nan_to_num(depth.astype(np.float32), nan=0.0) / 1000.0
                depth[(depth > 10) | (depth < 1e-3)] = 0
                c2w = np.loadtxt(str(stem) + ".pose.txt").astype(np.float32)
                return _recon_frame(_rgb(str(stem) + ".color.png"), depth, k, c2w, resolution)

            seqs.append(Sequence(f"{scene.name}/{folder.name}", len(ids), load))
    if not seqs:
        raise DatasetError(f"no sequences under {root}; expected layout: {SEVEN_SCENES_LAYOUT}")
    return seqs


NRGBD_SCENES = (
    "breakfast_room",
    "complete_kitchen",
    "green_room",
    "grey_white_room",
    "kitchen",
    "morning_apartment",
    "staircase",
    "thin_geometry",
    "whiteroom",
)
NRGBD_LAYOUT = "<root>/<scene>/{images/img{i}.png, depth/depth{i}.png (uint16 mm), poses.txt (4x4 c2w, OpenGL)}"


def _nrgbd_poses(path):
    lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()]
    poses = []
    for b in range(0, len(lines) - 3, 4):
        block = lines[b : b + 4]
        if "nan" in block[0]:
            poses.append(np.eye(4, dtype=np.float32))  # official: invalid pose -> identity, frame kept
            continue
        m = np.array([[float(v) for v in ln.split()] for ln in block], np.float32)
        m[:, 1:3] *= -1  # OpenGL -> OpenCV axes
        poses.append(m)
    return poses


def nrgbd(
    root: str | Path, max_frames: int | None = None, kf_every: int = 2, resolution: tuple[int, int] = (518, 392)
) -> list[Sequence]:
    root = Path(root)
    _need(root, NRGBD_LAYOUT)
    k = np.array([[554.2562584220408, 0, 320], [0, 554.2562584220408, 240], [0, 0, 1]], np.float32)
    seqs = []
    for scene in NRGBD_SCENES:
        folder = root / scene
        if not folder.is_dir():
            continue
        _need(folder / "poses.txt", NRGBD_LAYOUT)
        n = len(os.listdir(folder / "images"))
        ids = list(range(n))[:: min(kf_every, max(n // 2, 1))][:max_frames]
        poses = _nrgbd_poses(folder / "poses.txt")

        def load(i, folder=folder, ids=ids, poses=poses):
            j = ids[i]
            depth = cv2.imread(str(folder / "depth" / f"depth{j}.png"), cv2.IMREAD_UNCHANGED)
            if depth is None:
                raise DatasetError(f"cannot read {folder}/depth/depth{j}.png")
            depth = depth.astype(np.float32) / 1000.0
            depth[(depth > 10) | (depth < 1e-3)] = 0
            return _recon_frame(_rgb(folder / "images" / f"img{j}.png"), np.nan_to_num(depth), k, poses[j], resolution)

        seqs.append(Sequence(scene, len(ids), load))
    if not seqs:
        raise DatasetError(f"none of the NRGBD scenes under {root}; expected layout: {NRGBD_LAYOUT}")
    return seqs


# --------------------------------------------------------------------------------------
# Video depth (Bonn, KITTI, Sintel): `load_images_for_eval(size=518, crop=False)`


def eval_resize(rgb: np.ndarray, long_side: int = 518, patch: int = 14) -> np.ndarray:
    """The official depth-eval input: long side to 518 (Lanczos down, bicubic up, Python
    round), then resized (not cropped) to multiples of 14. -> float32 [H, W, 3]."""
    img = Image.fromarray(rgb)
    s = max(img.size)
    interp = LANCZOS if s > long_side else BICUBIC
    img = img.resize(tuple(int(round(x * long_side / s)) for x in img.size), interp)
    w, h = img.size
    half_w, half_h = ((2 * (w // 2)) // patch) * (patch // 2), ((2 * (h // 2)) // patch) * (patch // 2)
    img = img.resize((2 * half_w, 2 * half_h), LANCZOS)
    return np.asarray(img, np.float32) / 255.0


BONN_SEQUENCES = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")
BONN_LAYOUT = (
    "<root>/rgbd_bonn_dataset/rgbd_bonn_<seq>/{rgb_N/*.png, depth_N/*.png} (prepared), or the raw "
    "{rgb/, depth/} folders (frames 30..30+N are used); depth PNG = metres x 5000"
)


def bonn(root: str | Path, max_frames: int | None = 500, long_side: int = 518) -> list[Sequence]:
    root = Path(root)
    base = root / "rgbd_bonn_dataset" if (root / "rgbd_bonn_dataset").is_dir() else root
    _need(base, BONN_LAYOUT)
    seqs = []
    for seq in BONN_SEQUENCES:
        folder = base / f"rgbd_bonn_{seq}"
        if not folder.is_dir():
            continue
        rgb_dir, depth_dir = folder / f"rgb_{max_frames}", folder / f"depth_{max_frames}"
        if rgb_dir.is_dir() and depth_dir.is_dir():
            rgbs, depths = sorted(rgb_dir.iterdir()), sorted(depth_dir.iterdir())
        else:
            _need(folder / "rgb", BONN_LAYOUT)
            rgbs, depths = sorted((folder / "rgb").iterdir()), sorted((folder / "depth").iterdir())
            count = max(0, min(len(rgbs) - 30, len(depths) - 30, max_frames))
            rgbs, depths = rgbs[30 : 30 + count], depths[30 : 30 + count]

        def load(i, rgbs=rgbs, depths=depths):
            d = cv2.imread(str(depths[i]), cv2.IMREAD_UNCHANGED)
            if d is None:
                raise DatasetError(f"cannot read {depths[i]}")
            d = d.astype(np.float64) / 5000.0
            d[d == 0] = -1
            return {"image": eval_resize(_rgb(rgbs[i]), long_side), "depth": d}

        seqs.append(Sequence(seq, min(len(rgbs), len(depths)), load))
    if not seqs:
        raise DatasetError(f"no Bonn sequences under {root}; expected layout: {BONN_LAYOUT}")
    return seqs


KITTI_LAYOUT = (
    "<root>/depth_selection/val_selection_cropped/{image_gathered,groundtruth_depth_gathered}/<seq>/*.png "
    "(GT uint16 / 256 m)"
)


def kitti(root: str | Path, max_frames: int | None = None, long_side: int = 518) -> list[Sequence]:
    root = Path(root)
    base = root / "depth_selection" / "val_selection_cropped"
    _need(base / "image_gathered", KITTI_LAYOUT)
    seqs = []
    for seq in sorted(p.name for p in (base / "image_gathered").iterdir() if p.is_dir()):
        imgs = sorted((base / "image_gathered" / seq).glob("*.png"))[:max_frames]
        gts = sorted((base / "groundtruth_depth_gathered" / seq).glob("*.png"))[:max_frames]

        def load(i, imgs=imgs, gts=gts):
            d = cv2.imread(str(gts[i]), cv2.IMREAD_UNCHANGED).astype(np.float64) / 256.0
            d[d == 0] = -1
            return {"image": eval_resize(_rgb(imgs[i]), long_side), "depth": d}

        seqs.append(Sequence(seq, min(len(imgs), len(gts)), load))
    return seqs


SINTEL_LAYOUT = "<root>/training/{final/<seq>/*.png, depth/<seq>/*.dpt, camdata_left/<seq>/*.cam}"
SINTEL_POSE_SEQUENCES = (
    "alley_2",
    "ambush_4",
    "ambush_5",
    "ambush_6",
    "cave_2",
    "cave_4",
    "market_2",
    "market_5",
    "market_6",
    "shaman_3",
    "sleeping_1",
    "sleeping_2",
    "temple_2",
    "temple_3",
)
_SINTEL_TAG = 202021.25


def read_dpt(path: str | Path) -> np.ndarray:
    with open(path, "rb") as f:
        tag = np.fromfile(f, np.float32, 1)[0]
        if tag != np.float32(_SINTEL_TAG):
            raise DatasetError(f"{path}: not a Sintel .dpt file")
        w, h = np.fromfile(f, np.int32, 2)
        return np.fromfile(f, np.float32, w * h).reshape(h, w)


def read_cam(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Sintel .cam -> (K [3, 3], w2c [3, 4])."""
    with open(path, "rb") as f:
        tag = np.fromfile(f, np.float32, 1)[0]
        if tag != np.float32(_SINTEL_TAG):
            raise DatasetError(f"{path}: not a Sintel .cam file")
        k = np.fromfile(f, np.float64, 9).reshape(3, 3)
        w2c = np.fromfile(f, np.float64, 12).reshape(3, 4)
    return k, w2c


def sintel_depth(root: str | Path, max_frames: int | None = None, long_side: int = 518) -> list[Sequence]:
    root = Path(root)
    _need(root / "training" / "final", SINTEL_LAYOUT)
    seqs = []
    for seq in sorted(p.name for p in (root / "training" / "final").iterdir() if p.is_dir()):
        imgs = sorted((root / "training" / "final" / seq).glob("*.png"))[:max_frames]
        gts = sorted((root / "training" / "depth" / seq).glob("*.dpt"))[:max_frames]

        def load(i, imgs=imgs, gts=gts):
            return {"image": eval_resize(_rgb(imgs[i]), long_side), "depth": read_dpt(gts[i]).astype(np.float64)}

        seqs.append(Sequence(seq, min(len(imgs), len(gts)), load))
    return seqs


# --------------------------------------------------------------------------------------
# Camera pose (TUM-dynamics, Sintel): VGGT crop-mode input (518 wide)


def _crop_mode(rgb, width=518):
    from rvggt_jax.preprocess import preprocess

    return preprocess(rgb, width)


def _quat_pose(tx, ty, tz, qx, qy, qz, qw):
    from rvggt_jax.eval.pose_metrics import quat_wxyz_to_matrix

    m = np.eye(4)
    m[:3, :3] = quat_wxyz_to_matrix([qw, qx, qy, qz])
    m[:3, 3] = [tx, ty, tz]
    return m


def _read_tum_file(path):
    rows = []
    for line in Path(path).read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            rows.append([float(v) for v in line.split()[:8]] if len(line.split()) >= 8 else line.split())
    return rows


def associate(first_ts: list[float], second_ts: list[float], max_dt: float = 0.02) -> list[tuple[int, int]]:
    """TUM's associate rule: pairs with |dt| < max_dt, greedily by |dt|, sorted by first."""
    cands = sorted(
        (abs(a - b), i, j) for i, a in enumerate(first_ts) for j, b in enumerate(second_ts) if abs(a - b) < max_dt
    )
    used_i, used_j, pairs = set(), set(), []
    for _, i, j in cands:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            pairs.append((i, j))
    return sorted(pairs)


TUM_LAYOUT = (
    "<root>/<seqdir>/{rgb_N/*.png, groundtruth_N.txt} (prepared), or the raw {rgb.txt, groundtruth.txt, rgb/} "
    "(associated within 0.02 s, first N)"
)


def tum_dynamics(root: str | Path, max_frames: int | None = 90, width: int = 518) -> list[Sequence]:
    root = Path(root)
    _need(root, TUM_LAYOUT)
    seqs = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        prepared = folder / f"rgb_{max_frames}"
        if prepared.is_dir() and (folder / f"groundtruth_{max_frames}.txt").is_file():
            images = sorted(prepared.glob("*.png"))
            gt = [r for r in _read_tum_file(folder / f"groundtruth_{max_frames}.txt")]
        elif (folder / "rgb.txt").is_file() and (folder / "groundtruth.txt").is_file():
            rgb_rows = [
                ln.split()
                for ln in (folder / "rgb.txt").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")
            ]
            gt_rows = [r for r in _read_tum_file(folder / "groundtruth.txt")]
            pairs = associate([float(r[0]) for r in rgb_rows], [r[0] for r in gt_rows])[:max_frames]
            images = [folder / rgb_rows[i][1] for i, _ in pairs]
            gt = [gt_rows[j] for _, j in pairs]
        else:
            continue

        def load(i, images=images, gt=gt):
            ts, *pose = gt[i]
            return {"image": _crop_mode(_rgb(images[i]), width), "c2w": _quat_pose(*pose), "timestamp": ts}

        seqs.append(Sequence(folder.name, min(len(images), len(gt)), load))
    if not seqs:
        raise DatasetError(f"no TUM sequences under {root}; expected layout: {TUM_LAYOUT}")
    return seqs


def sintel_pose(root: str | Path, max_frames: int | None = None, width: int = 518) -> list[Sequence]:
    root = Path(root)
    _need(root / "training" / "camdata_left", SINTEL_LAYOUT)
    seqs = []
    for seq in SINTEL_POSE_SEQUENCES:
        imgs = sorted((root / "training" / "final" / seq).glob("*.png"))[:max_frames]
        cams = sorted((root / "training" / "camdata_left" / seq).glob("*.cam"))[:max_frames]
        if not imgs:
            continue
        c2ws = []
        for c in cams:
            _, w2c = read_cam(c)
            m = np.eye(4)
            m[:3] = w2c
            c2ws.append(np.linalg.inv(m))
        centre = np.mean([m[:3, 3] for m in c2ws], axis=0)
        for m in c2ws:
            m[:3, 3] -= centre

        def load(i, imgs=imgs, c2ws=c2ws, cams=cams):
            ts = float(re.findall(r"\d+", cams[i].stem)[-1])
            return {"image": _crop_mode(_rgb(imgs[i]), width), "c2w": c2ws[i], "timestamp": ts}

        seqs.append(Sequence(seq, min(len(imgs), len(cams)), load))
    return seqs


DATASETS = {
    "7scenes": ("recon", seven_scenes),
    "nrgbd": ("recon", nrgbd),
    "bonn": ("depth", bonn),
    "kitti": ("depth", kitti),
    "sintel-depth": ("depth", sintel_depth),
    "tum": ("pose", tum_dynamics),
    "sintel-pose": ("pose", sintel_pose),
}
