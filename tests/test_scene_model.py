"""The scene folder as the 3D tools read it: the COLMAP model read back by pycolmap (the
real client), binary and text, against cameras.json, where each reader looks for it
(sparse/0 for COLMAP and gsplat, colmap/sparse/0 for nerfstudio, images/ beside both);
nerfstudio's transforms.json against cameras.json through the OpenCV -> OpenGL axis
change; and given intrinsics carried, mapped through the preprocessing, by every export
(one given camera: one COLMAP camera). The tracks themselves: tests/test_scene_tracks.py."""

import json

import numpy as np
import pytest

from rvggt_jax.app.exports import colmap_image_name
from rvggt_jax.cli import main

pycolmap = pytest.importorskip("pycolmap", reason="the dev extra installs pycolmap")


@pytest.fixture(scope="module")
def given_run(images, weights, tmp_path_factory):
    """One run with known intrinsics (binary model), and the same frames with the text model."""
    root = tmp_path_factory.mktemp("scene")
    common = ["reconstruct", str(images), *weights, "--max-frames", "4", "--intrinsics", "80,78,35.5,27.5"]
    assert main([*common, "--out", str(root / "bin")]) == 0
    assert main([*common, "--out", str(root / "txt"), "--colmap-text"]) == 0
    return root


def _cameras(out):
    return json.loads((out / "cameras.json").read_text())


@pytest.mark.parametrize("model", ["bin", "txt"])
def test_pycolmap_reads_the_model_back_with_the_exported_cameras(given_run, images, model):
    import cv2

    from rvggt_jax.pose import intrinsics_after_preprocess

    out = given_run / model
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    cams = _cameras(out)
    assert cams["intrinsics"] == "given"
    frames = cams["frames"]
    record = json.loads((out / "run.json").read_text())
    # Given intrinsics are never left out (only a non-finite pose could be).
    finite = [f for f in frames if np.isfinite(f["w2c"]).all()]
    assert rec.num_reg_images() == len(finite) == 4 - record["colmap_cameras_left_out"]
    assert rec.num_points3D() == record["points"]
    assert rec.num_cameras() == record["colmap_cameras"] == 1  # --intrinsics: one camera, shared
    assert rec.compute_num_observations() == record["colmap_observations"] > 0
    for image in rec.images.values():  # every points2D names its point, whose track names it back
        for j, p in enumerate(image.points2D):
            assert any(
                e.image_id == image.image_id and e.point2D_idx == j for e in rec.points3D[p.point3D_id].track.elements
            )
    tracked = [p for p in rec.points3D.values() if p.track.length()]
    assert tracked and all(p.track.length() >= 2 for p in tracked)  # COLMAP's bundle adjustment needs two
    suffix = "bin" if model == "bin" else "txt"
    for name in ("cameras", "images", "points3D"):  # nerfstudio's colmap/sparse/0: the same files
        assert (out / f"colmap/sparse/0/{name}.{suffix}").read_bytes() == (
            out / f"sparse/0/{name}.{suffix}"
        ).read_bytes()
    by_name = {img.name: img for img in rec.images.values()}
    for f in finite:
        image = by_name[colmap_image_name(f["name"])]
        camera = rec.cameras[image.camera_id]
        src = cv2.imread(str(images / f["name"]))
        k = intrinsics_after_preprocess((80.0, 78.0, 35.5, 27.5), src.shape[:2], (56, 70))
        want = [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5]  # COLMAP's pixel centres are at +0.5
        assert camera.model.name == "PINHOLE" and (camera.width, camera.height) == (70, 56)
        if model == "bin":
            assert list(camera.params) == want  # exactly the mapped values
        else:
            np.testing.assert_allclose(camera.params, want, rtol=1e-15)
        np.testing.assert_allclose(f["intrinsics"], k, rtol=1e-12)  # cameras.json carries them too
        w2c = image.cam_from_world().matrix()
        np.testing.assert_allclose(w2c, np.asarray(f["w2c"]), rtol=1e-5, atol=1e-6)
        assert (out / "images" / image.name).is_file()
    pycolmap.bundle_adjustment(pycolmap.Reconstruction(str(out / "sparse/0")))  # runs on the model as written


def test_transforms_json_is_cameras_json_in_nerfstudios_convention(given_run):
    out = given_run / "bin"
    cams = _cameras(out)["frames"]
    transforms = json.loads((out / "transforms.json").read_text())
    assert transforms["camera_model"] == "PINHOLE" and (out / transforms["ply_file_path"]).is_file()
    # The identity, as nerfstudio writes it: else, with colmap/sparse/0 beside it, nerfstudio's
    # NerfstudioDataParser applies its old COLMAP axis swap to every pose.
    assert transforms["applied_transform"] == [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
    finite = [f for f in cams if np.isfinite(f["w2c"]).all()]
    assert len(transforms["frames"]) == len(finite)
    for f, t in zip(finite, transforms["frames"]):
        assert t["file_path"].startswith("images/") and (out / t["file_path"]).is_file()
        c2w_gl = np.asarray(t["transform_matrix"])
        c2w_cv = c2w_gl @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL (y up, z back) back to OpenCV
        np.testing.assert_allclose(c2w_cv[:3], np.asarray(f["c2w"]), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(c2w_gl[3], [0, 0, 0, 1])
        k = np.asarray(f["intrinsics"])
        assert [t["fl_x"], t["fl_y"], t["cx"], t["cy"]] == [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5]
        assert (t["w"], t["h"]) == (70, 56)


def test_predicted_intrinsics_are_said_so(images, weights, tmp_path):
    out = tmp_path / "o"
    assert main(["reconstruct", str(images), *weights, "--max-frames", "2", "--out", str(out)]) == 0
    assert _cameras(out)["intrinsics"] == "predicted"
    assert json.loads((out / "run.json").read_text())["intrinsics"] == "predicted"


def _colmap_text_model(folder, cameras, images):
    """A COLMAP text model by hand (cameras: id -> (model, w, h, params); images: name -> camera id)."""
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text(
        "# Camera list\n"
        + "".join(f"{i} {m} {w} {h} {' '.join(map(repr, p))}\n" for i, (m, w, h, p) in cameras.items())
    )
    lines = [f"{n} 1 0 0 0 0 0 0 {cam} {name}\n\n" for n, (name, cam) in enumerate(images.items(), 1)]
    (folder / "images.txt").write_text("# Image list\n" + "".join(lines))
    (folder / "points3D.txt").write_text("")
    return folder


@pytest.mark.slow
def test_an_intrinsics_file_gives_each_frame_its_camera_in_every_export(weights, tmp_path):
    """Two cameras in a binary COLMAP model (written by pycolmap from a text one), mapped to
    the frames by image name through images.bin; the second camera calibrated at twice the
    frames' resolution (scaled to it). The exported model, read back by pycolmap, carries
    each frame's camera mapped through the preprocessing."""
    from rvggt_jax.pose import intrinsics_after_preprocess
    from rvggt_jax.testing import write_images

    # 140x100 frames at the canonical 70-px width: resized to 70x56 (the height rounded to
    # the patch grid: x by 1/2, y by 0.56), so the mapping is no identity, and the run is
    # the canonical run's program.
    images = write_images(tmp_path / "frames", 4, size=(140, 100))
    names = sorted(p.name for p in images.iterdir())
    text = _colmap_text_model(
        tmp_path / "calib_txt",
        {1: ("PINHOLE", 140, 100, [162.0, 158.0, 70.25, 50.25]), 2: ("SIMPLE_PINHOLE", 280, 200, [300.0, 139.5, 99.5])},
        {name: 1 + i % 2 for i, name in enumerate(names)},
    )
    (tmp_path / "calib").mkdir()
    pycolmap.Reconstruction(str(text)).write_binary(str(tmp_path / "calib"))
    out = tmp_path / "out"
    args = ["reconstruct", str(images), *weights, "--out", str(out)]
    assert main([*args, "--intrinsics-file", str(tmp_path / "calib" / "cameras.bin")]) == 0

    # OpenCV's convention (pixel centres at integers: COLMAP's c - 0.5); camera 2 at the
    # frames' 140x100: f 300 / 2, c as COLMAP scales it (139.5 / 2, 99.5 / 2) - 0.5
    given = {1: (162.0, 158.0, 69.75, 49.75), 2: (150.0, 150.0, 69.25, 49.25)}
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    assert rec.num_cameras() == rec.num_reg_images()  # two cameras given: one COLMAP camera per image
    by_name = {img.name: img for img in rec.images.values()}
    frames = _cameras(out)["frames"]
    assert _cameras(out)["intrinsics"] == "given" and [f["name"] for f in frames] == names
    # frame 0 by hand: f (162 / 2, 158 * 0.56), c ((69.75 + 0.5) / 2 - 0.5, (49.75 + 0.5) * 0.56 - 0.5)
    np.testing.assert_allclose(frames[0]["intrinsics"], [[81, 0, 34.625], [0, 88.48, 27.64], [0, 0, 1]], rtol=1e-12)
    checked = 0
    for i, f in enumerate(frames):
        k = intrinsics_after_preprocess(given[1 + i % 2], (100, 140), (56, 70))
        np.testing.assert_allclose(f["intrinsics"], k, rtol=1e-12)
        if np.isfinite(f["w2c"]).all():
            camera = rec.cameras[by_name[colmap_image_name(f["name"])].camera_id]
            assert (camera.width, camera.height) == (70, 56)
            want = [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5]  # back in COLMAP's convention
            np.testing.assert_allclose(camera.params, want, rtol=1e-12)
            checked += 1
    assert checked == rec.num_reg_images() >= 1  # given intrinsics: only a non-finite pose leaves a camera out
    record = json.loads((out / "run.json").read_text())
    assert record["intrinsics_given"] == {
        "file": str(tmp_path / "calib" / "cameras.bin"),
        "frames": "by name",
        "cameras": 2,
    }


def _frame(name, index, hw=(56, 70)):
    from rvggt_jax.app.frames import Frame

    return Frame(index, index, name, np.zeros((*hw, 3), np.float32), hw)


def test_intrinsics_files_of_each_kind_resolve_per_frame(tmp_path, capsys):
    """JSON one camera / by file name (nerfstudio's transforms.json as is) / in order; COLMAP
    text with one camera; a distortion model warns, a fisheye is refused, a frame the file
    misses and another aspect ratio are one-line errors."""
    from rvggt_jax.app import UserError
    from rvggt_jax.app.known_cameras import read_file

    one = tmp_path / "one.json"
    one.write_text(json.dumps({"fx": 60, "fy": 61, "cx": 35, "cy": 28}))
    assert read_file(one).for_frame(_frame("a.png", 3)) == (60.0, 61.0, 35.0, 28.0)

    nerfstudio = tmp_path / "transforms.json"
    nerfstudio.write_text(
        json.dumps(
            {
                "fl_x": 140.0,
                "fl_y": 140.0,
                "cx": 69.5,
                "cy": 55.5,
                "w": 140,
                "h": 112,
                "frames": [{"file_path": "images/a.png"}, {"file_path": "images/b.png", "fl_x": 100.0, "fl_y": 90.0}],
            }
        )  # fmt: skip
    )
    known = read_file(nerfstudio)
    # nerfstudio's pixel centres are at +0.5: (69.5, 55.5) at 140x112 is (34.75, 27.75) at 70x56, then - 0.5
    assert known.for_frame(_frame("a.png", 0)) == (70.0, 70.0, 34.25, 27.25)
    assert known.for_frame(_frame("b.png", 1)) == (50.0, 45.0, 34.25, 27.25)
    with pytest.raises(UserError, match="no camera for frame c.png"):
        known.for_frame(_frame("c.png", 2))
    with pytest.raises(UserError, match="another aspect ratio"):
        known.for_frame(_frame("a.png", 0, hw=(70, 70)))

    ordered = tmp_path / "ordered.json"
    ordered.write_text(json.dumps([{"fx": 1, "fy": 1, "cx": 0, "cy": 0}, {"fx": 2, "fy": 2, "cx": 0, "cy": 0}]))
    assert read_file(ordered).for_frame(_frame("x", 1)) == (2.0, 2.0, 0.0, 0.0)
    with pytest.raises(UserError, match="no camera"):
        read_file(ordered).for_frame(_frame("x", 2))

    radial = _colmap_text_model(tmp_path / "radial", {1: ("SIMPLE_RADIAL", 70, 56, [50.0, 35.0, 28.0, 0.1])}, {})
    assert read_file(radial / "cameras.txt").for_frame(_frame("q.png", 0)) == (50.0, 50.0, 34.5, 27.5)
    warned = capsys.readouterr().err
    assert warned.startswith("warning:") and "distortion is ignored" in warned and warned.count("\n") == 1
    fisheye = _colmap_text_model(tmp_path / "fish", {1: ("OPENCV_FISHEYE", 70, 56, [50, 50, 35, 28, 0, 0, 0, 0])}, {})
    with pytest.raises(UserError, match="not a pinhole"):
        read_file(fisheye / "cameras.txt")
    two = _colmap_text_model(
        tmp_path / "two", {1: ("PINHOLE", 70, 56, [1, 1, 0, 0]), 2: ("PINHOLE", 70, 56, [2, 2, 0, 0])}, {}
    )
    (two / "images.txt").unlink()
    with pytest.raises(UserError, match="no images.txt beside it"):
        read_file(two / "cameras.txt")
