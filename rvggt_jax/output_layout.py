"""The names of a run's output folder, one table: every writer, the viewer and the
folder contract (`output_folder`: --overwrite, the refusals) read them from here.

    points.ply        the capped, optionally voxel-thinned point cloud
    scene.glb         the points and a frustum per camera (glTF binary)
    cameras.json      each frame's w2c, c2w, intrinsics and pose encoding
    trajectory.txt    the camera path, TUM format
    retrieval.json    each frame's retrieved history frames and their scores
    loops.json        the revisits found in the retrieval
    transforms.json   nerfstudio's camera file
    preview.png       a rendering of the points from the first camera
    run.json          the run record (written first, finished last)
    depth/NNNNNN.png       16-bit depth, NNNNNN the frame's stream number (6 digits)
    depth/NNNNNN_conf.npy  its confidence, float32
    images/NAME.png        the model input frames the COLMAP cameras describe
    sparse/0/, colmap/sparse/0/  the COLMAP model (COLMAP's and nerfstudio's places)
"""

POINTS = "points.ply"
SCENE = "scene.glb"
CAMERAS = "cameras.json"
TRAJECTORY = "trajectory.txt"
RETRIEVAL = "retrieval.json"
LOOPS = "loops.json"
TRANSFORMS = "transforms.json"
PREVIEW = "preview.png"
RUN = "run.json"

DEPTH = "depth"
IMAGES = "images"
SPARSE = "sparse/0"  # COLMAP's and gsplat's
NERFSTUDIO_SPARSE = "colmap/sparse/0"  # nerfstudio's (ns-process-data's layout), the same files

FILES = (POINTS, SCENE, CAMERAS, TRAJECTORY, RETRIEVAL, LOOPS, RUN, PREVIEW, TRANSFORMS)
FOLDERS = ("colmap", DEPTH, IMAGES, "sparse")  # the top-level folders a run writes
# Every folder a run writes into, relative to the output folder (kept when an earlier run's files go).
WRITTEN_FOLDERS = ("colmap", "colmap/sparse", NERFSTUDIO_SPARSE, "sparse", SPARSE)


def depth_stem(number: int) -> str:
    """The frame's stem in depth/: its stream number, six digits."""
    return f"{number:06d}"


def depth_png(number: int) -> str:
    return f"{DEPTH}/{depth_stem(number)}.png"


def depth_conf(number: int) -> str:
    return f"{DEPTH}/{depth_stem(number)}_conf.npy"
