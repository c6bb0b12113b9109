"""The COLMAP model's observations (tracks) on constructed scenes with exact ground truth:
a wall and a panel before it, seen by five cameras panning sideways (every pixel's depth
and every camera known analytically). Written through the real export path (the point
sink's spool, `write_scene`), read back by pycolmap: each point's track is its source
pixel plus exactly the frames that truly see it (the panel hides the wall behind it),
the stored errors are the tracks' true reprojection errors, and a bundle adjustment runs
on the model without raising them. Also: names valid in every format, one shared camera
when one was given, the spool's frame and pixel records through the cap and an abort,
and COLMAP's own tools on the export (where Debian's colmap is installed)."""

import os
import shutil
import subprocess
import urllib.parse

import numpy as np
import pytest

from rvggt_jax.app import exports, known_cameras, scene_files, scene_model, scene_tracks, sinks
from rvggt_jax.app.frames import Frame

pycolmap = pytest.importorskip("pycolmap", reason="the dev extra installs pycolmap")

HW = (48, 64)
K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
WALL_Z, PANEL_Z, PANEL = 6.0, 3.0, (0.4, 0.3)  # the panel: |x| <= 0.4, |y| <= 0.3 at z = 3


def camera_c2w(n: int = 5) -> np.ndarray:
    """[n, 3, 4]: centres along x from -1 to 1, each with its own small yaw."""
    c2w = np.zeros((n, 3, 4))
    for i, (x, a) in enumerate(zip(np.linspace(-1, 1, n), np.linspace(-0.08, 0.06, n))):
        c2w[i, :, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        c2w[i, :, 3] = [x, 0.05 * i, 0]
    return c2w


def w2c_of(c2w: np.ndarray) -> np.ndarray:
    rot = c2w[:3, :3].T
    return np.concatenate([rot, -rot @ c2w[:3, 3:]], 1)


def _panel_hit(points: np.ndarray) -> np.ndarray:
    return (np.abs(points[..., 0]) <= PANEL[0]) & (np.abs(points[..., 1]) <= PANEL[1])


def render(c2w: np.ndarray, k: np.ndarray = K, hw=HW) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z-depth float [H, W], surface int [H, W]: 0 wall, 1 panel, world points [H, W, 3])
    at every pixel centre (OpenCV's: integers)."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones(u.shape)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    s_wall, s_panel = (WALL_Z - o[2]) / rays[..., 2], (PANEL_Z - o[2]) / rays[..., 2]
    panel = _panel_hit(o + s_panel[..., None] * rays)
    depth = np.where(panel, s_panel, s_wall)  # camera z of a ray is 1: the ray parameter is the z-depth
    return depth, panel.astype(int), o + depth[..., None] * rays


def truly_seen(points: np.ndarray, on_panel: np.ndarray, c2w: np.ndarray, surface: np.ndarray, k=K, hw=HW):
    """(seen bool [N], clear bool [N], uv [N, 2]) of world points [N, 3] in camera c2w, by
    geometry: in bounds and in front, and for a wall point no panel on the way to it.
    clear: the 3x3 pixels around its projection are one surface in `surface` (the
    frame's render) and it is not on the image's edge: no half-pixel question."""
    h, w = hw
    cam = (points - c2w[:3, 3]) @ c2w[:3, :3]
    z = cam[:, 2]
    uv = cam[:, :2] / z[:, None] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]
    inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    o = c2w[:3, 3]
    lam = (PANEL_Z - o[2]) / (points[:, 2] - o[2])
    hidden = ~on_panel & _panel_hit(o + lam[:, None] * (points - o))
    col, row = np.floor(uv + 0.5).astype(int).T
    around = np.stack(
        [surface[np.clip(row + dv, 0, h - 1), np.clip(col + du, 0, w - 1)] for dv in (-1, 0, 1) for du in (-1, 0, 1)]
    )
    edge = np.minimum(np.abs(uv + 0.5), np.abs(uv - [w - 0.5, h - 0.5])).min(1) < 1e-3
    clear = (around.min(0) == around.max(0)) & ~edge
    return inside & ~hidden, clear | ~inside, uv


def finished_frames(c2w_all: np.ndarray, names=None, k=K, hw=HW, colours=None):
    """Every frame's `FinishedFrame`: its depth and every pixel's point, with its pixel."""
    frames = []
    for t, c2w in enumerate(c2w_all):
        depth, _, world = render(c2w, k, hw)
        image = colours[t] if colours is not None else np.full((*hw, 3), 0.5, np.float32)
        rows, cols = np.nonzero(np.ones(hw, bool))
        name = names[t] if names else f"frame_{t:03d}.png"
        frames.append(
            sinks.FinishedFrame(
                number=t,
                source=Frame(t, t, name, image, hw),
                depth=depth.astype(np.float32),
                depth_conf=np.ones(hw, np.float32),
                w2c=w2c_of(c2w).astype(np.float32),
                c2w=c2w.astype(np.float32),
                k=k,
                points=world.reshape(-1, 3).astype(np.float32),
                colors=np.round(image.reshape(-1, 3) * 255).astype(np.uint8),
                pixels=np.stack([cols, rows], 1).astype(np.int32),
            )
        )
    return frames


def export(tmp_path, frames, text=False, intrinsics=None, max_points=0, voxel=0.0, images=True, w2c=None):
    """`write_scene` on `frames` through the real sinks (spool, images/); returns (out, record)."""
    from rvggt_jax.app.reconstruct import OutputSettings

    out = tmp_path / "out"
    out.mkdir()
    written = sinks.Written(out)
    spool = exports.PointSpool(out)
    frame_sinks = [sinks.PointSink(spool)] + ([sinks.ColmapImageSink(written)] if images else [])
    for f in frames:
        for sink in frame_sinks:
            sink.add(f)
    n = len(frames)
    w2c = np.stack([f.w2c for f in frames]) if w2c is None else w2c
    streamed = scene_files.Streamed(
        numbers=list(range(n)),
        names=[f.source.name for f in frames],
        image_hw=HW if frames[0].depth.shape == HW else frames[0].depth.shape,
        pose_enc=np.zeros((n, 9), np.float32),
        cameras=sinks.Cameras(w2c=w2c, c2w=np.stack([f.c2w for f in frames]), k=np.stack([f.k for f in frames])),
        selected=np.full((n, 1), -1, np.int32),
        scores=np.zeros((n, 1), np.float32),
        score_spread=np.zeros((n, 2), np.float32),
        revisits=False,
    )
    settings = OutputSettings(colmap_text=text, intrinsics=intrinsics, max_points=max_points, voxel=voxel)
    record = scene_files.write_scene(streamed, spool, settings, written)
    spool.close()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # every spool gone
    return out, record


def _observed(rec, n_points: int, n_images: int):
    """(seen bool [N, T], xy float [N, T, 2]) of a pycolmap model whose point i has id i + 1."""
    seen, xy = np.zeros((n_points, n_images), bool), np.full((n_points, n_images, 2), np.nan)
    for image in rec.images.values():
        for p in image.points2D:
            seen[p.point3D_id - 1, image.image_id - 1] = True
            xy[p.point3D_id - 1, image.image_id - 1] = p.xy
    return seen, xy


@pytest.mark.parametrize("text", [False, True], ids=["bin", "txt"])
def test_tracks_are_the_true_co_visible_observations(tmp_path, text):
    c2w = camera_c2w()
    frames = finished_frames(c2w)
    out, record = export(tmp_path, frames, text=text)
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    n, t_count = sum(len(f.points) for f in frames), len(frames)
    assert rec.num_points3D() == n and rec.num_reg_images() == t_count
    assert rec.compute_num_observations() == record["colmap_observations"]
    seen, xy = _observed(rec, n, t_count)
    for i, p in rec.points3D.items():  # points2D and tracks name each other
        assert sorted((e.image_id - 1) for e in p.track.elements) == list(np.flatnonzero(seen[i - 1]))
        for e in p.track.elements:
            assert rec.images[e.image_id].points2D[e.point2D_idx].point3D_id == i

    # The points are the spool's (frame by frame, every pixel row-major), numbered cell by cell.
    order = scene_tracks.cell_order(np.concatenate([f.points for f in frames]))
    source = np.repeat(np.arange(t_count), HW[0] * HW[1])[order]
    pixel = np.concatenate([f.pixels for f in frames])[order]
    points = np.concatenate([f.points for f in frames]).astype(np.float64)[order]
    on_panel = np.concatenate([render(c)[1].ravel() == 1 for c in c2w])[order]
    rows = np.arange(n)
    tracked = seen.any(1)
    assert seen[rows, source][tracked].all()  # its own frame, at the pixel it came from, in COLMAP's centres
    np.testing.assert_array_equal(xy[rows, source][tracked], pixel[tracked] + 0.5)

    truth, clear = np.zeros((n, t_count), bool), np.zeros((n, t_count), bool)
    for t in range(t_count):
        want, clear[:, t], uv = truly_seen(points, on_panel, c2w[t], render(c2w[t])[1])
        truth[:, t] = want | (source == t)
        both = seen[:, t] & want & (source != t)
        np.testing.assert_array_equal(xy[both, t], np.floor(uv[both] + 0.5) + 0.5)  # the pixel it falls in
    clear[rows, source] = True
    decided = clear.all(1)
    assert decided.mean() > 0.9  # few points with a half-pixel question in some frame
    # Seen truly at least twice: the true observations exactly; else no track (COLMAP's minimum).
    np.testing.assert_array_equal(seen[decided], truth[decided] & (truth[decided].sum(1) >= 2)[:, None])
    hidden = decided[:, None] & ~truth & clear
    hidden &= np.stack([truly_seen(points, on_panel, c, render(c)[1])[2][:, 0] > 0 for c in c2w], 1)
    assert hidden.sum() > 500 and (truth[decided].sum(1) >= 3).sum() > 5000  # both sides of the occlusion
    assert (decided & ~tracked).sum() > 100  # and points only their own frame sees (the wall's edges)

    errors = np.array([rec.points3D[i + 1].error for i in range(n)])
    assert (errors[~tracked] == -1).all()  # COLMAP's "no error" (a Point3D's default)
    rec.update_point_3d_errors()  # pycolmap's own: the mean over each track
    np.testing.assert_allclose(errors[tracked], [rec.points3D[i + 1].error for i in rows[tracked]], atol=1e-9)
    assert errors.max() < 0.5  # exact geometry: the sub-pixel place of the projections only


def test_bundle_adjustment_runs_and_does_not_raise_the_error(tmp_path):
    """Points off their pixel's ray (as the point head's are): the source observations carry
    a true reprojection error; pycolmap's bundle adjustment on the model lowers it."""
    c2w = camera_c2w()
    frames = finished_frames(c2w)
    rng = np.random.default_rng(0)
    every = slice(None, None, 7)
    noisy = [
        sinks.FinishedFrame(
            **{
                **f.__dict__,
                "points": (f.points[every] + rng.normal(0, 0.02, f.points[every].shape)).astype(np.float32),
                "colors": f.colors[every],
                "pixels": f.pixels[every],
            }
        )
        for f in frames
    ]
    out, _ = export(tmp_path, noisy, images=False)
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    written = rec.compute_mean_reprojection_error()  # the stored errors' mean (a track-less point's -1 left out)

    def mean_error() -> float:  # recomputed by pycolmap, over the points with a track
        rec.update_point_3d_errors()
        return float(np.mean([p.error for p in rec.points3D.values() if p.track.length()]))

    before = mean_error()
    assert 0.05 < before == pytest.approx(written, rel=1e-9)
    assert rec.compute_mean_track_length() > 2
    pycolmap.bundle_adjustment(rec)
    assert mean_error() < before


def test_unusable_cameras_drop_their_observations(tmp_path):
    c2w = camera_c2w()
    frames = finished_frames(c2w)
    w2c = np.stack([f.w2c for f in frames])
    w2c[2, 0, 0] = np.nan  # left out of the model (random weights make such cameras)
    out, record = export(tmp_path, frames, w2c=w2c)
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    assert record["colmap_cameras_left_out"] == 1 and sorted(rec.images) == [1, 2, 4, 5]
    assert all(e.image_id != 3 for p in rec.points3D.values() for e in p.track.elements)
    per_frame = HW[0] * HW[1]
    from_frame_2 = [rec.points3D[i] for i in range(2 * per_frame + 1, 3 * per_frame + 1)]
    assert sum(p.track.length() > 0 for p in from_frame_2) > 0.5 * per_frame  # still seen by the others
    empty = [p for p in rec.points3D.values() if p.track.length() == 0]
    assert all(p.error == -1 for p in empty)  # COLMAP's "no error"


def test_one_given_camera_is_one_colmap_camera(tmp_path):
    flag = known_cameras.from_flag("50,50,31.5,23.5")
    assert scene_files.one_camera(flag) and not scene_files.one_camera(None)
    cam, other = known_cameras.Camera((50, 50, 31.5, 23.5)), known_cameras.Camera((60, 60, 31.5, 23.5))
    assert scene_files.one_camera(known_cameras.KnownIntrinsics("f", by_name={"a.png": cam, "a": cam}))
    assert scene_files.one_camera(known_cameras.KnownIntrinsics("f", in_order=(cam, cam)))
    assert not scene_files.one_camera(known_cameras.KnownIntrinsics("f", by_name={"a": cam, "b": other}))
    frames = finished_frames(camera_c2w(3))
    out, record = export(tmp_path, frames, intrinsics=flag)
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    assert record["colmap_cameras"] == rec.num_cameras() == 1
    assert {img.camera_id for img in rec.images.values()} == {1}
    assert list(rec.cameras[1].params) == [50.0, 50.0, 32.0, 24.0]  # COLMAP's centres at +0.5


def test_one_camera_where_the_frames_still_differ_is_one_each(tmp_path):
    """A given camera maps to frames of other input sizes differently: one COLMAP camera each."""
    views = [scene_model.View(f"{i}.png", np.eye(4)[:3], K * [[1 + i], [1], [1]], HW) for i in range(2)]
    model = scene_model.write_colmap(
        tmp_path, views, np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), None, one_camera=True
    )
    assert model.cameras == 2 and model.observations == 0
    assert pycolmap.Reconstruction(str(tmp_path / "sparse/0")).num_cameras() == 2


@pytest.mark.parametrize("text", [False, True], ids=["bin", "txt"])
def test_names_round_trip_through_colmap_readers(tmp_path, text):
    """A frame named with a newline, a space, a non-UTF-8 byte, a "%" or non-ASCII letters:
    the one export name is valid UTF-8 with no whitespace, its image is written under it,
    and pycolmap reads it back from images.bin and images.txt."""
    names = ["line\nbreak.png", "a b.jpg", os.fsdecode(b"caf\xe9\xff.png"), "100%.png", "日本 é.png"]
    frames = finished_frames(camera_c2w(len(names)), names=names)
    out, _ = export(tmp_path, frames, text=text)
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    by_id = {img.image_id: img.name for img in rec.images.values()}
    want = [exports.colmap_image_name(n) for n in names]
    assert [by_id[i + 1] for i in range(len(names))] == want
    assert want[:4] == ["line%0Abreak.png", "a%20b.png", "caf%E9%FF.png", "100%25.png"]
    assert want[4] == "日本%20é.png"  # printable UTF-8 stays as it is
    for name, exported in zip(names, want):
        assert (out / "images" / exported).is_file()
        stem = os.fsencode(name).rsplit(b".", 1)[0]
        assert urllib.parse.unquote_to_bytes(exported[: -len(".png")]) == stem  # injective: it decodes back
    import json

    transforms = json.loads((out / "transforms.json").read_text())
    assert [f["file_path"] for f in transforms["frames"]] == [f"images/{n}" for n in want]


def test_escaped_names_are_one_colmap_field():
    special = [0x3000, 0xFEFF, 0x2028, 0x2029, 0x180E, 0x1F600, 0xE000, 0x10FFFF]
    for ch in map(chr, [*range(0x2100), *special, *range(0x2100, 0x110000, 251)]):
        if 0xD800 <= ord(ch) < 0xE000:
            continue
        name = exports.escaped_name(ch)
        assert name.encode("utf-8") and len(name.split()) == 1 and len(name.split(" ")) == 1 and "/" not in name
        assert urllib.parse.unquote_to_bytes(name) == ch.encode("utf-8")
    assert exports.escaped_name(os.fsdecode(b"\x80")) == "%80"
    assert exports.colmap_image_name("v_000001") == "v_000001.png"


def test_voxel_merged_point_keeps_its_first_points_source():
    xyz = np.array([[0.01, 0, 0], [5.1, 5, 5], [0.02, 0, 0], [5.2, 5, 5]], np.float32)
    merged, rgb, first = exports.voxel_downsample(xyz, np.zeros((4, 3), np.uint8), 0.5)
    assert sorted(first.tolist()) == [0, 1] and len(merged) == 2  # {0, 2} and {1, 3}: each group's first
    for m, f in zip(merged, first):
        assert np.linalg.norm(m - xyz[f]) < 0.06  # the group's mean, near its first point
    _, _, every = exports.voxel_downsample(xyz, np.zeros((4, 3), np.uint8), 0)
    assert every.tolist() == [0, 1, 2, 3]


def test_voxel_export_observes_merged_points_at_their_first_source(tmp_path):
    frames = finished_frames(camera_c2w(3))
    out, record = export(tmp_path, frames, voxel=0.05)
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    every = np.concatenate([f.points for f in frames])
    merged, _, first = exports.voxel_downsample(every, np.zeros((len(every), 3), np.uint8), 0.05)
    first = first[scene_tracks.cell_order(merged)]  # the export numbers them cell by cell
    assert rec.num_points3D() == record["points"] == len(first) < len(every)
    source, pixel = first // (HW[0] * HW[1]), np.concatenate([f.pixels for f in frames])[first]
    tracked = 0
    for i, (s, p) in enumerate(zip(source, pixel)):
        elements = {e.image_id: e.point2D_idx for e in rec.points3D[i + 1].track.elements}
        if elements:
            tracked += 1
            np.testing.assert_array_equal(rec.images[s + 1].points2D[elements[s + 1]].xy, p + 0.5)
    assert tracked > 0.8 * len(first)


def _frame_with(t: int, n: int):
    """A frame whose n points encode where they come from: xyz = (t, u, v)."""
    pixels = np.stack([np.arange(n) % 7, np.arange(n) // 7], 1).astype(np.int32)
    xyz = np.column_stack([np.full(n, t), pixels]).astype(np.float32)
    return sinks.FinishedFrame(
        t, None, np.full((4, 5), t + 1.0, np.float32), None, None, None, None, xyz, np.zeros((n, 3), np.uint8), pixels
    )


def test_spool_cap_and_abort_keep_points_sources_and_depths_together(tmp_path):
    spool = exports.PointSpool(tmp_path)
    sink = sinks.PointSink(spool)
    for t, n in enumerate([30, 40, 50]):
        sink.add(_frame_with(t, n))
    sink.keep_first(2)  # an abort cut the third frame's chunk
    assert (spool.count, spool.frames) == (70, 2) and spool.depth(2) is None
    sink.add(_frame_with(2, 20))  # (a resumed sink goes on from there)
    assert spool.frames == 3 and spool.depth(2)[0, 0] == 3.0 and spool.depth(1)[0, 0] == 2.0
    for max_points in (0, 25):
        rec = spool.sample_records(max_points)
        assert len(rec) == (90 if not max_points else 25)
        np.testing.assert_array_equal(rec["xyz"], np.column_stack([rec["frame"], rec["u"], rec["v"]]))
    spool.add(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.uint8))  # no source known
    assert (spool.sample_records(0)["frame"][-2:] == exports.NO_FRAME).all()
    spool.close()
    assert spool._file.closed and spool._depths.closed  # nameless temporaries: closing frees them
    assert not list(tmp_path.iterdir())


def test_depth_spool_is_float16_with_nan_where_it_cannot_hold_the_depth(tmp_path):
    spool = exports.PointSpool(tmp_path)
    depth = np.array([[1.0, 3.14159, 250.5, -1.0, np.inf, 1e-6, 1e6, np.nan]], np.float32)
    spool.add_depth(depth)
    back = spool.depth(0)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back[0, :3], depth[0, :3], rtol=2**-11)
    assert np.isnan(back[0, 3:]).all()
    with pytest.raises(ValueError):
        spool.add_depth(np.ones((2, 2), np.float32))
    spool.close()


def test_hard_links_or_copies_for_nerfstudios_folder(tmp_path, monkeypatch):
    views = [scene_model.View("a.png", np.eye(4)[:3], K, HW)]
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    scene_model.write_colmap(tmp_path / "linked", views, *empty)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        a, b = (tmp_path / "linked" / d / name for d in ("sparse/0", "colmap/sparse/0"))
        assert os.stat(a).st_ino == os.stat(b).st_ino  # one file on disk

    def no_links(*_, **__):
        raise PermissionError(1, "Operation not permitted")  # FAT, some network filesystems

    monkeypatch.setattr(os, "link", no_links)
    scene_model.write_colmap(tmp_path / "copied", views, *empty)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        a, b = (tmp_path / "copied" / d / name for d in ("sparse/0", "colmap/sparse/0"))
        assert os.stat(a).st_ino != os.stat(b).st_ino and a.read_bytes() == b.read_bytes()
    assert not [p for p in (tmp_path / "copied").rglob(".*")]  # no temporary left


def _textured_frames(n: int = 4, hw=(120, 160), every: int = 16):
    """Frames whose images are the scene's texture (random grey cells on the wall and the
    panel), enough for SIFT features to match; every 16th pixel's point (a quick BA)."""
    k = np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]])
    c2w = camera_c2w(n)
    c2w[:, 0, 3] *= 0.4
    rng = np.random.default_rng(0)
    texture = rng.random((2, 400, 400))
    colours = []
    for c in c2w:
        _, surface, world = render(c, k, hw)
        cell = np.clip(np.floor((world[..., :2] + 5) / 0.15).astype(int), 0, 399)  # about 3 px
        grey = texture[surface, cell[..., 1], cell[..., 0]]
        colours.append(np.repeat(grey[..., None], 3, -1).astype(np.float32))
    frames = [
        sinks.FinishedFrame(
            **{**f.__dict__, "points": f.points[::every], "colors": f.colors[::every], "pixels": f.pixels[::every]}
        )
        for f in finished_frames(c2w, k=k, hw=hw, colours=colours)
    ]
    return frames, k


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("colmap") is None, reason="COLMAP's command line (Debian: apt-get install colmap)")
def test_colmap_bundle_adjuster_and_point_triangulator_take_the_export(tmp_path):
    frames, k = _textured_frames()
    flag = known_cameras.from_flag(",".join(map(str, (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))))
    out, _ = export(tmp_path, frames, intrinsics=flag)

    def colmap(*args):
        run = subprocess.run(["colmap", *map(str, args)], capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]

    (tmp_path / "ba").mkdir()
    colmap("bundle_adjuster", "--input_path", out / "sparse/0", "--output_path", tmp_path / "ba")
    adjusted = pycolmap.Reconstruction(str(tmp_path / "ba"))
    assert adjusted.num_points3D() == pycolmap.Reconstruction(str(out / "sparse/0")).num_points3D()

    db, tri = tmp_path / "db.db", tmp_path / "tri"
    tri.mkdir()
    colmap(
        "feature_extractor",
        *("--database_path", db, "--image_path", out / "images"),
        *("--ImageReader.camera_model", "PINHOLE", "--ImageReader.single_camera", 1, "--SiftExtraction.use_gpu", 0),
    )
    colmap("exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", 0)
    colmap(
        "point_triangulator",
        *("--database_path", db, "--image_path", out / "images", "--input_path", out / "sparse/0"),
        *("--output_path", tri, "--clear_points", 1),
    )
    triangulated = pycolmap.Reconstruction(str(tri))
    # SIFT's own matches, triangulated with the exported poses and intrinsics, fit them to a
    # fraction of a pixel: the poses, the shared camera and the +0.5 pixel convention hold.
    assert triangulated.num_points3D() > 100 and triangulated.compute_mean_reprojection_error() < 0.5


@pytest.mark.parametrize("points", ["depth", "pointmap"])
def test_kept_points_name_the_pixel_each_point_comes_from(points):
    """kept_points' mask, as pixels (u, v): each kept point is its map's value there."""
    from rvggt_jax.pose import unproject_depth

    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 5, (1, *HW, 1)).astype(np.float32)
    world = rng.normal(size=(1, *HW, 3)).astype(np.float32)
    world[0, 3, 4] = np.nan  # not finite: not kept
    outputs = {"depth": depth, "depth_conf": rng.random((1, *HW)), "world_points": world}
    outputs["world_points_conf"] = rng.random((1, *HW))
    c2w = camera_c2w(1)
    cams = sinks.Cameras(w2c=w2c_of(c2w[0])[None], c2w=c2w, k=K[None])
    frame = Frame(0, 0, "a.png", rng.random((*HW, 3)).astype(np.float32), HW)
    choice = sinks.PointChoice(points=points, conf_percentile=50)
    xyz, rgb, pixels = sinks.kept_points(outputs, 0, frame, cams, choice)
    assert len(xyz) == len(pixels) > 0.4 * HW[0] * HW[1] and pixels.dtype == np.int32
    full = unproject_depth(depth[0, ..., 0], K, c2w[0]) if points == "depth" else world[0]
    np.testing.assert_array_equal(xyz, full[pixels[:, 1], pixels[:, 0]].astype(np.float32))
    np.testing.assert_array_equal(rgb, np.round(frame.image[pixels[:, 1], pixels[:, 0]] * 255).astype(np.uint8))


def test_the_cell_culling_leaves_out_only_points_a_frame_cannot_observe():
    """A camera panning along a wall sees part of it a frame: the cells it cannot see are
    skipped (most of the points, most frames), and every observation is still found, the
    same as visiting every point in every frame."""
    from experiments.bench_tracks import scene

    frames, hw = 12, (30, 40)
    k, w2c, depth = scene(frames, hw, span=30.0)
    rng = np.random.default_rng(0)
    frame, rest = np.divmod(rng.choice(frames * hw[0] * hw[1], 6000, replace=False), hw[0] * hw[1])
    v, u = np.divmod(rest, hw[1])
    z = depth[frame, v, u].astype(np.float64)
    xyz = (np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], 1) - w2c[frame, :, 3]).astype(
        np.float32
    )
    order = scene_tracks.cell_order(xyz)
    points = scene_tracks.TrackPoints.of(xyz[order], frame[order], np.stack([u, v], 1)[order])
    every = scene_tracks.TrackPoints.of(xyz[order], frame[order], np.stack([u, v], 1)[order])
    object.__setattr__(every, "candidates", lambda *a: np.arange(len(every)))
    visited = 0
    for t in range(frames):
        culled = scene_tracks.image_observations(points, t, w2c[t], k, depth[t])
        full = scene_tracks.image_observations(every, t, w2c[t], k, depth[t])
        assert len(full.point) > 0
        np.testing.assert_array_equal(culled.point, full.point)
        np.testing.assert_array_equal(culled.xy, full.xy)
        visited += len(points.candidates(t, w2c[t], k, depth[t], scene_tracks.DEPTH_TOLERANCE))
    assert visited < 0.5 * frames * len(xyz), visited / (frames * len(xyz))
