"""The scene folder as the 3D tools read it: the COLMAP model read back by pycolmap (the
real client), binary and text, against cameras.json; nerfstudio's transforms.json
against cameras.json through the OpenCV -> OpenGL axis change; and given intrinsics
carried, mapped through the preprocessing, by every export."""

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
    rec = pycolmap.Reconstruction(str(out / "colmap/sparse/0"))
    cams = _cameras(out)
    assert cams["intrinsics"] == "given"
    frames = cams["frames"]
    record = json.loads((out / "run.json").read_text())
    # Given intrinsics are never left out (only a non-finite pose could be).
    finite = [f for f in frames if np.isfinite(f["w2c"]).all()]
    assert rec.num_reg_images() == len(finite) == 4 - record["colmap_cameras_left_out"]
    assert rec.num_points3D() == record["points"]
    by_name = {img.name: img for img in rec.images.values()}
    for f in finite:
        image = by_name[colmap_image_name(f["name"])]
        camera = rec.cameras[image.camera_id]
        src = cv2.imread(str(images / f["name"]))
        k = intrinsics_after_preprocess((80.0, 78.0, 35.5, 27.5), src.shape[:2], (56, 70))
        want = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
        assert camera.model.name == "PINHOLE" and (camera.width, camera.height) == (70, 56)
        if model == "bin":
            assert list(camera.params) == want  # exactly the mapped values
        else:
            np.testing.assert_allclose(camera.params, want, rtol=1e-15)
        np.testing.assert_allclose(f["intrinsics"], k, rtol=1e-12)  # cameras.json carries them too
        w2c = image.cam_from_world().matrix()
        np.testing.assert_allclose(w2c, np.asarray(f["w2c"]), rtol=1e-5, atol=1e-6)
        assert (out / "colmap/images" / image.name).is_file()


def test_transforms_json_is_cameras_json_in_nerfstudios_convention(given_run):
    out = given_run / "bin"
    cams = _cameras(out)["frames"]
    transforms = json.loads((out / "transforms.json").read_text())
    assert transforms["camera_model"] == "PINHOLE" and (out / transforms["ply_file_path"]).is_file()
    finite = [f for f in cams if np.isfinite(f["w2c"]).all()]
    assert len(transforms["frames"]) == len(finite)
    for f, t in zip(finite, transforms["frames"]):
        assert (out / t["file_path"]).is_file()
        c2w_gl = np.asarray(t["transform_matrix"])
        c2w_cv = c2w_gl @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL (y up, z back) back to OpenCV
        np.testing.assert_allclose(c2w_cv[:3], np.asarray(f["c2w"]), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(c2w_gl[3], [0, 0, 0, 1])
        k = np.asarray(f["intrinsics"])
        assert [t["fl_x"], t["fl_y"], t["cx"], t["cy"]] == [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
        assert (t["w"], t["h"]) == (70, 56)


def test_predicted_intrinsics_are_said_so(images, weights, tmp_path):
    out = tmp_path / "o"
    assert main(["reconstruct", str(images), *weights, "--max-frames", "2", "--out", str(out)]) == 0
    assert _cameras(out)["intrinsics"] == "predicted"
    assert json.loads((out / "run.json").read_text())["intrinsics"] == "predicted"
