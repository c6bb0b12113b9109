"""The scene export's glTF 2.0 binary (.glb): one point cloud and one small triangle mesh
per camera, every array in the file's one binary chunk.

Written to the Khronos glTF 2.0 specification (the GLB container: a 12-byte header, a JSON
chunk padded with spaces and a BIN chunk padded with zeros, each to 4 bytes; accessors
aligned to their component size). Our own writer rather than trimesh's scene export: that
import alone costs about half a second of every run (it pulls in scipy.spatial), and its
export of the default 5,000,000 points takes about 3 s where this one takes about 1.3 s
(BENCHMARKS.md, "The scene's .glb").
"""

import json
import struct

import numpy as np

_FLOAT, _UNSIGNED_BYTE, _UNSIGNED_INT = 5126, 5121, 5125  # accessor componentType
_POINTS, _TRIANGLES = 0, 4  # primitive mode
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963  # bufferView target
_MAGIC, _VERSION, _JSON, _BIN = 0x46546C67, 2, 0x4E4F534A, 0x004E4942


class _Buffer:
    """The binary chunk being assembled, with its bufferViews and accessors."""

    def __init__(self):
        self.parts: list[bytes | memoryview] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: np.ndarray, target: int, stride: int | None = None) -> int:
        """A bufferView of `data`'s bytes (C order), started on a 4-byte boundary."""
        pad = -self.size % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": data.nbytes, "target": target}
        if stride is not None:
            view["byteStride"] = stride
        self.parts.append(memoryview(np.ascontiguousarray(data)).cast("B"))  # joined once, at the end
        self.size += data.nbytes
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, view: int, component: int, count: int, kind: str, offset: int = 0, **extra) -> int:
        self.accessors.append(
            {"bufferView": view, "byteOffset": offset, "componentType": component, "count": count, "type": kind} | extra
        )
        return len(self.accessors) - 1


def finite_points(points: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(float32 [P', 3], uint8 [P', 3]): the rows a .glb can hold, finite once in float32
    (a value finite in float64 can overflow there)."""
    with np.errstate(over="ignore"):  # an overflow is left out just below
        xyz = np.asarray(points, np.float32)
    finite = np.isfinite(xyz).all(1)
    return xyz[finite], np.asarray(colours, np.uint8)[finite]


def _bounds(xyz: np.ndarray) -> dict:
    """POSITION's required min and max, per axis."""
    return {"min": xyz.min(0).tolist(), "max": xyz.max(0).tolist()}


def scene_glb(
    points: np.ndarray,
    colours: np.ndarray,
    meshes: list[tuple[str, np.ndarray]],
    faces: np.ndarray,
    mesh_colour: tuple[int, int, int],
) -> bytes:
    """The .glb file of a point cloud and of meshes that share one face list.

    Args:
      points: float [P, 3] positions (rows with a non-finite value are left out: glTF's
        bounds must be numbers); colours: uint8 [P, 3] RGB.
      meshes: (node name, float [V, 3] vertices) each, all of one V; every one drawn with
        `faces` (a mesh with a non-finite vertex is left out).
      faces: int [F, 3] vertex indices into each mesh's V vertices.
      mesh_colour: the meshes' RGB (0-255), their material's base colour.
    """
    buffer, nodes, gltf_meshes = _Buffer(), [], []
    xyz, rgb = finite_points(points, colours)
    if len(xyz):
        rgba = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
        position = buffer.accessor(buffer.view(xyz, _ARRAY_BUFFER), _FLOAT, len(xyz), "VEC3", **_bounds(xyz))
        colour = buffer.accessor(buffer.view(rgba, _ARRAY_BUFFER), _UNSIGNED_BYTE, len(xyz), "VEC4", normalized=True)
        gltf_meshes.append(
            {
                "name": "points",
                "primitives": [{"attributes": {"POSITION": position, "COLOR_0": colour}, "mode": _POINTS}],
            }
        )
        nodes.append({"name": "points", "mesh": 0})
    materials = []
    with np.errstate(over="ignore"):  # an overflow is left out just below
        meshes = [(name, np.asarray(v, np.float32)) for name, v in meshes]
    meshes = [(name, v) for name, v in meshes if np.isfinite(v).all()]
    if meshes:
        vertices = np.stack([v for _, v in meshes])  # [M, V, 3]
        indices = buffer.accessor(
            buffer.view(np.asarray(faces, np.uint32).reshape(-1), _ELEMENT_ARRAY_BUFFER),
            _UNSIGNED_INT,
            faces.size,
            "SCALAR",
        )
        shared = buffer.view(vertices, _ARRAY_BUFFER, stride=12)
        materials = [
            {
                "pbrMetallicRoughness": {
                    "baseColorFactor": [c / 255 for c in mesh_colour] + [1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 1.0,
                },
                "doubleSided": True,
            }
        ]
        for j, ((name, _), v) in enumerate(zip(meshes, vertices)):
            at = buffer.accessor(shared, _FLOAT, len(v), "VEC3", offset=j * v.nbytes, **_bounds(v))
            primitive = {"attributes": {"POSITION": at}, "indices": indices, "material": 0, "mode": _TRIANGLES}
            gltf_meshes.append({"name": name, "primitives": [primitive]})
            nodes.append({"name": name, "mesh": len(gltf_meshes) - 1})
    document = {
        "asset": {"version": "2.0", "generator": "rvggt-jax"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))} if nodes else {}],  # an empty list is invalid
    }
    if nodes:
        document |= {"nodes": nodes, "meshes": gltf_meshes}
    if materials:
        document["materials"] = materials
    if buffer.size:
        document |= {
            "buffers": [{"byteLength": buffer.size}],
            "bufferViews": buffer.views,
            "accessors": buffer.accessors,
        }
    document = json.dumps(document, allow_nan=False, separators=(",", ":")).encode()
    return _container(document, buffer.parts, buffer.size)


def _container(document: bytes, binary: list[bytes | memoryview], size: int) -> bytes:
    """The GLB header and chunks (the BIN chunk, `binary`'s `size` bytes, only when there
    is binary data), joined in one copy."""
    document += b" " * (-len(document) % 4)
    pad = b"\0" * (-size % 4)
    chunks = [struct.pack("<II", len(document), _JSON), document]
    if size:
        chunks += [struct.pack("<II", size + len(pad), _BIN), *binary, pad]
    total = 12 + sum(map(len, chunks))
    if total >= 2**32:  # the header's length is 32 bits
        raise ValueError(f"the scene is {total / 2**30:.1f} GiB, more than a .glb holds (4 GiB)")
    return b"".join([struct.pack("<III", _MAGIC, _VERSION, total), *chunks])
