"""How long the scene's .glb takes to write: our glTF writer (`rvggt_jax/app/gltf.py`) against
trimesh's scene export (what wrote it before), on random points and a line of cameras; each
repeat in this process, trimesh's import timed apart (a run pays it once).

  python -m experiments.bench_glb --points 5000000 --cameras 200 --out runs/glb
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def trimesh_glb(xyz, rgb, c2w, k, image_hw) -> bytes:
    """The scene as trimesh exported it (the tool's writer before gltf.py)."""
    import trimesh

    from rvggt_jax.app.exports import FRUSTUM_COLOUR, frustum_mesh

    scene = trimesh.Scene()
    scene.add_geometry(trimesh.PointCloud(xyz, colors=np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)))
    extent = float(np.ptp(xyz, axis=0).max())
    for i, (m, ki) in enumerate(zip(c2w, k)):
        v, f = frustum_mesh(m, ki, image_hw, 0.05 * extent)
        mesh = trimesh.Trimesh(v, f, process=False)
        mesh.visual.face_colors = [*FRUSTUM_COLOUR, 255]
        scene.add_geometry(mesh, node_name=f"camera_{i:06d}")
    return scene.export(file_type="glb")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--cameras", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="runs/glb")
    args = ap.parse_args(argv)
    from rvggt_jax.app.exports import glb_bytes
    from rvggt_jax.attention_choice import machine_fingerprint

    rng = np.random.default_rng(0)
    xyz = rng.standard_normal((args.points, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (args.points, 3), dtype=np.uint8)
    c2w = np.tile(np.eye(4), (args.cameras, 1, 1))
    c2w[:, 0, 3] = np.arange(args.cameras) * 0.1
    k = np.tile(np.array([[50.0, 0, 35], [0, 50.0, 28], [0, 0, 1]]), (args.cameras, 1, 1))
    start = time.perf_counter()
    import trimesh  # noqa: F401 - its import, timed

    record = {"points": args.points, "cameras": args.cameras, "trimesh_import_s": time.perf_counter() - start}
    for name, write in (("ours", glb_bytes), ("trimesh", trimesh_glb)):
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            data = write(xyz, rgb, c2w, k, (56, 70))
            times.append(round(time.perf_counter() - start, 3))
        record[name] = {"seconds": times, "bytes": len(data)}
    record["machine"] = machine_fingerprint()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_glb.json").write_text(json.dumps(record, indent=1))
    print(json.dumps({key: record[key] for key in ("trimesh_import_s", "ours", "trimesh")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
