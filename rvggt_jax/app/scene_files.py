"""The files written once the stream has ended: cameras, trajectory, retrieval, the
revisits (loops.json, `revisits`), the capped point cloud, the COLMAP model with its
tracks (`scene_model`, `scene_tracks`) and nerfstudio's transforms.json, the GLB scene
and the preview."""

import dataclasses

import numpy as np

from rvggt_jax import output_layout as layout
from rvggt_jax.app import exports, revisits, scene_model, scene_tracks
from rvggt_jax.app.known_cameras import KnownIntrinsics
from rvggt_jax.app.sinks import Cameras, Written
from rvggt_jax.files import write_json

CAMERA_CONVENTION = "OpenCV (x right, y down, z forward); w2c maps world to camera; world = camera of frame 0"


@dataclasses.dataclass(frozen=True)
class Streamed:
    """What the stream loop kept of every finished frame (n of them).

    Attributes:
      numbers: their frame numbers in the stream (int, n).
      names: their names in the input (n).
      image_hw: (H, W) the model's frame size.
      pose_enc: float32 [n, 9]; cameras: their `Cameras` (converted once, per chunk).
      selected: int32 [n, N] history frames attended (-1 padded); scores: float32 [n, N].
      score_spread: float32 [n, 2] each frame's relevance over every cached frame: mean, std.
      revisits: write loops.json (False when the frames were localised against a map: their
        numbers and the map's are not one sequence, so a gap between them means nothing).
    """

    numbers: list[int]
    names: list[str]
    image_hw: tuple[int, int]
    pose_enc: np.ndarray
    cameras: Cameras
    selected: np.ndarray
    scores: np.ndarray
    score_spread: np.ndarray
    revisits: bool = True


def one_camera(known: KnownIntrinsics | None) -> bool:
    """Whether the given intrinsics are one camera for every frame: the flag or a file with
    one camera (read as `every_frame`), or a file whose entries all hold the same camera."""
    if known is None:
        return False
    return known.every_frame is not None or len({*known.by_name.values(), *known.in_order}) == 1


def write_scene(streamed: Streamed, spool: exports.PointSpool, settings, written: Written) -> dict:
    """Writes the scene files through `written` (into --out) and returns their
    part of the run record. `settings`: the run's `OutputSettings`."""
    intrinsics = _write_cameras(streamed, settings, written)
    loops = _write_retrieval(streamed, settings, written)
    record = _write_points_and_models(streamed, spool, settings, written)
    return {  # run.json's order, as before the split
        "frames": len(streamed.names),
        "first_frame": streamed.numbers[0],
        "image_size_hw": list(streamed.image_hw),
        "points": record.pop("points"),
        "points_from": settings.points,
        "intrinsics": intrinsics,
        "intrinsics_given": settings.intrinsics.record() if settings.intrinsics else None,
        "point_export": record.pop("point_export"),
        "depth_png_scale": exports.DEPTH_PNG_SCALE if settings.depth_maps else None,
        **record,
        "loops": len(loops) if loops is not None else None,
    }


def _write_cameras(s: Streamed, settings, written: Written) -> str:
    """cameras.json and trajectory.txt; returns where the intrinsics came from."""
    cams = s.cameras
    frames = [
        {
            "frame": number,
            "name": name,
            "image_size_hw": list(s.image_hw),
            "w2c": cams.w2c[i].tolist(),
            "c2w": cams.c2w[i].tolist(),
            "intrinsics": cams.k[i].tolist(),
            "pose_enc": s.pose_enc[i].tolist(),
        }
        for i, (number, name) in enumerate(zip(s.numbers, s.names))
    ]
    intrinsics = "given" if settings.intrinsics else "predicted"
    write_json(
        written.out_dir / layout.CAMERAS, {"convention": CAMERA_CONVENTION, "intrinsics": intrinsics, "frames": frames}
    )
    written.write(layout.TRAJECTORY, exports.tum_lines(s.numbers, cams.c2w))
    return intrinsics


def _write_retrieval(s: Streamed, settings, written: Written) -> list | None:
    """retrieval.json, and loops.json where the run found its own revisits (None: a
    localised run, whose retrieved frames are the map's)."""
    retrieval = [
        {
            "frame": number,
            "selected": [int(f) for f in row if f >= 0],
            "scores": [float(v) for f, v in zip(row, scores) if f >= 0],
        }
        for number, row, scores in zip(s.numbers, s.selected, s.scores)
    ]
    write_json(written.out_dir / layout.RETRIEVAL, {"frames": retrieval})
    if not s.revisits:
        return None
    mean, std = s.score_spread[:, 0], s.score_spread[:, 1]
    loops = revisits.find_revisits(
        np.asarray(s.numbers), s.selected, s.scores, mean, std, settings.loop_gap, settings.loop_z
    )
    write_json(written.out_dir / layout.LOOPS, revisits.loops_json(loops, settings.loop_gap, settings.loop_z))
    return loops


def _write_points_and_models(s: Streamed, spool: exports.PointSpool, settings, written: Written) -> dict:
    """points.ply, the COLMAP model, transforms.json, scene.glb and preview.png from the
    spooled points (capped, voxel-thinned); returns their part of the record."""
    cams = s.cameras
    records = spool.sample_records(settings.max_points)
    sampled = len(records)
    xyz, rgb, first = exports.voxel_downsample(records["xyz"], records["rgb"], settings.voxel)
    order = scene_tracks.cell_order(xyz)  # numbered cell by cell: each frame's track pass reads runs
    xyz, rgb, first = xyz[order], rgb[order], first[order]
    source = records[first]  # a merged point keeps its first point's source observation
    points = scene_tracks.TrackPoints.of(xyz, source["frame"], np.stack([source["u"], source["v"]], 1))
    del records, source
    written.write(layout.POINTS, exports.ply_bytes(xyz, rgb))
    views = [
        scene_model.View(exports.colmap_image_name(n), cams.w2c[i], cams.k[i], s.image_hw)
        for i, n in enumerate(s.names)
    ]

    def observe(i: int, w2c: np.ndarray) -> scene_tracks.Observations:  # frame i's, its depth from the spool
        return scene_tracks.image_observations(points, i, w2c, cams.k[i], spool.depth(i))

    model = scene_model.write_colmap(
        written.out_dir,
        views,
        xyz,
        rgb,
        observe,
        text=settings.colmap_text,
        one_camera=one_camera(settings.intrinsics),
    )
    written.write(layout.TRANSFORMS, scene_model.transforms_json(views))
    written.write(layout.SCENE, exports.glb_bytes(xyz, rgb, cams.c2w, cams.k, s.image_hw))
    written.write(layout.PREVIEW, exports.preview_png_bytes(xyz, rgb, cams.c2w, cams.k, s.image_hw))
    return {
        "points": int(len(xyz)),
        "point_export": {
            "kept_points": spool.count,
            "max_points": settings.max_points,
            "thinning": "random subset" if sampled < spool.count else "none",
            "voxel": settings.voxel,
        },
        "colmap_cameras_left_out": sum(not v.usable for v in views),
        "colmap_model": scene_model.SPARSE + (" (text)" if settings.colmap_text else " (binary)"),
        "colmap_cameras": model.cameras,
        "colmap_observations": model.observations,
        "colmap_depth_tolerance": scene_tracks.DEPTH_TOLERANCE,
    }
