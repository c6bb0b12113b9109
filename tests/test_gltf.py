"""The scene export's .glb (rvggt_jax/app/gltf.py): read back by trimesh (what users load it
with) to the same points, colours and cameras, and checked by the Khronos glTF validator
(npm's gltf-validator, which .ci/run installs in .venv/gltf; elsewhere that check skips
without it): no error and no warning, for a full scene and the degenerate ones."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from rvggt_jax.app.exports import FRUSTUM_COLOUR, frustum_mesh, glb_bytes

VALIDATOR = Path(__file__).resolve().parents[1] / ".venv" / "gltf" / "node_modules" / "gltf-validator"
# Every file named on the command line: its error and warning counts and first messages, one JSON line each.
VALIDATE = """
const validator = require(process.argv[1]);
const fs = require("fs");
(async () => {
  for (const path of process.argv.slice(2)) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(path)));
    const issues = report.issues;
    const first = issues.messages.slice(0, 5);
    console.log(JSON.stringify({errors: issues.numErrors, warnings: issues.numWarnings, messages: first}));
  }
})();
"""


def _scene(points: int = 500, cameras: int = 5, seed: int = 0):
    rng = np.random.default_rng(seed)
    xyz = rng.standard_normal((points, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (points, 3), dtype=np.uint8)
    c2w = np.tile(np.eye(4), (cameras, 1, 1))
    c2w[:, 0, 3] = np.arange(cameras) * 0.1
    k = np.tile(np.array([[50.0, 0, 35], [0, 50.0, 28], [0, 0, 1]]), (cameras, 1, 1))
    return xyz, rgb, c2w, k


def test_the_scene_reads_back_as_its_points_colours_and_cameras(tmp_path):
    import trimesh

    xyz, rgb, c2w, k = _scene()
    xyz[3] = [np.nan, 0, 0]  # a point and a camera with non-finite values are left out
    c2w[2, 1, 1] = np.inf
    path = tmp_path / "scene.glb"
    path.write_bytes(glb_bytes(xyz, rgb, c2w, k, (56, 70)))
    scene = trimesh.load(path)
    keep = np.arange(len(xyz)) != 3
    cloud = scene.geometry["points"]
    np.testing.assert_array_equal(cloud.vertices, xyz[keep])
    np.testing.assert_array_equal(np.asarray(cloud.colors), np.concatenate([rgb[keep], np.full((499, 1), 255)], 1))
    assert sorted(scene.geometry) == ["camera_000000", "camera_000001", "camera_000003", "camera_000004", "points"]
    extent = float(np.ptp(xyz[keep], axis=0).max())  # the frustums' size: the kept cloud's extent
    for name in ("camera_000000", "camera_000004"):
        mesh = scene.geometry[name]
        i = int(name.split("_")[1])
        vertices, faces = frustum_mesh(c2w[i], k[i], (56, 70), 0.05 * extent)
        transform, _ = scene.graph.get(name)
        np.testing.assert_array_equal(transform, np.eye(4))
        np.testing.assert_allclose(mesh.vertices, vertices, rtol=0, atol=1e-6)  # stored as float32
        np.testing.assert_array_equal(mesh.faces, faces)
        assert list(mesh.visual.material.baseColorFactor) == [*FRUSTUM_COLOUR, 255]


_SIZES = {5126: 4, 5125: 4, 5121: 1}  # componentType -> bytes
_COMPONENTS = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}


def _check_structure(data: bytes) -> dict:
    """The GLB container and every view and accessor against glTF 2.0's layout rules (what
    the Khronos validator checks first), in Python: the document, parsed strictly."""
    import struct

    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    json_length, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A and json_length % 4 == 0
    document = json.loads(data[20 : 20 + json_length], parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    at = 20 + json_length
    if at == len(data):  # no binary chunk: nothing may refer to one
        assert "buffers" not in document and "accessors" not in document
        return document
    bin_length, bin_type = struct.unpack_from("<II", data, at)
    assert bin_type == 0x004E4942 and bin_length % 4 == 0 and at + 8 + bin_length == len(data)
    size = document["buffers"][0]["byteLength"]
    assert size <= bin_length <= size + 3
    for view in document["bufferViews"]:
        assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= size
    for accessor in document["accessors"]:
        view = document["bufferViews"][accessor["bufferView"]]
        element = _SIZES[accessor["componentType"]] * _COMPONENTS[accessor["type"]]
        stride = view.get("byteStride", element)
        assert accessor["byteOffset"] % _SIZES[accessor["componentType"]] == 0 and accessor["count"] >= 1
        assert accessor["byteOffset"] + stride * (accessor["count"] - 1) + element <= view["byteLength"]
    for mesh in document.get("meshes", []):
        position = document["accessors"][mesh["primitives"][0]["attributes"]["POSITION"]]
        assert len(position["min"]) == len(position["max"]) == 3
    return document


def _cases() -> dict:
    xyz, rgb, c2w, k = _scene()
    none, no_cameras = np.zeros((0, 3), np.float32), (c2w[:0], k[:0])
    degenerate = k.copy()
    degenerate[1, 0, 0] = np.nan  # as a random model predicts some (cameras.json's null)
    degenerate[2, 1, 1] = 0.0  # a zero focal: an infinite pyramid, left out
    degenerate[3, 0, 0] = 1e-40  # finite in float64, an infinite pyramid in float32
    degenerate[4, 1, 1] = np.inf  # an infinite focal: a flat, finite pyramid, left out as non-finite
    overflow = xyz.astype(np.float64)
    overflow[7] = [1e39, 0, 0]  # finite in float64, not in float32
    return {
        "full": (xyz, rgb, c2w, k),
        "degenerate cameras": (xyz, rgb, c2w, degenerate),
        "a point past float32": (overflow, rgb, c2w, k),
        "no points": (none, rgb[:0], c2w, k),
        "no cameras": (xyz, rgb, *no_cameras),
        "nothing": (none, rgb[:0], *no_cameras),
        "one point of three": (np.array([[0, 0, np.inf], [1, 2, 3], [np.nan, 0, 0]], np.float32), rgb[:3], *no_cameras),
    }


@pytest.mark.filterwarnings("error")
def test_every_case_keeps_the_layout_rules_and_leaves_out_what_is_not_finite():
    counts = {}
    for name, (points, colours, poses, intrinsics) in _cases().items():
        document = _check_structure(glb_bytes(points, colours, poses, intrinsics, (56, 70)))
        nodes = [n["name"] for n in document.get("nodes", [])]
        counts[name] = (nodes.count("points"), sum(n.startswith("camera_") for n in nodes))
    assert counts == {
        "full": (1, 5),
        "degenerate cameras": (1, 1),  # cameras 1 to 4 left out
        "a point past float32": (1, 5),
        "no points": (0, 5),
        "no cameras": (1, 0),
        "nothing": (0, 0),
        "one point of three": (1, 0),
    }


def _validate(paths: list[Path]) -> list[dict]:
    node = shutil.which("node")
    if node is None or not VALIDATOR.is_dir():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"the glTF validator is missing (node and {VALIDATOR}: .ci/run installs them)")
        pytest.skip(
            "needs node and npm's gltf-validator in .venv/gltf (npm install --prefix .venv/gltf gltf-validator)"
        )
    done = subprocess.run([node, "-e", VALIDATE, str(VALIDATOR), *map(str, paths)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    return [json.loads(line) for line in done.stdout.splitlines()]


@pytest.mark.filterwarnings("error")
def test_the_khronos_validator_finds_no_error_or_warning(tmp_path):
    cases = _cases()
    paths = []
    for i, (points, colours, poses, intrinsics) in enumerate(cases.values()):
        paths.append(tmp_path / f"{i}.glb")
        paths[-1].write_bytes(glb_bytes(points, colours, poses, intrinsics, (56, 70)))
    reports = _validate(paths)
    assert len(reports) == len(cases)
    for name, report in zip(cases, reports):
        assert (report["errors"], report["warnings"]) == (0, 0), (name, report)
