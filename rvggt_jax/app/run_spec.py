"""What one `rvggt reconstruct` run is given: `Run`, with its export settings."""

import dataclasses
from collections.abc import Callable
from pathlib import Path

from rvggt_jax.app import sinks
from rvggt_jax.app.frames import FrameSource
from rvggt_jax.app.known_cameras import KnownIntrinsics
from rvggt_jax.config import (
    DEFAULT_CHUNK,
    DEFAULT_CONF_PERCENTILE,
    DEFAULT_LOOP_GAP,
    DEFAULT_LOOP_Z,
    DEFAULT_MAX_POINTS,
    ModelConfig,
    StreamOptions,
)


@dataclasses.dataclass(frozen=True)
class OutputSettings:
    """Attributes:
    chunk: frames per jitted scan call.
    conf_percentile: per frame, drop the points below this percentile of confidence.
    voxel: voxel size for downsampling the point cloud (0 = off).
    depth_maps: write depth/ (16-bit PNG + confidence .npy per frame).
    max_points: at most this many points in points.ply / scene.glb / COLMAP (a uniform
      random subset of all the kept points, seeded; 0 = no cap, memory then grows with
      the video); the voxel downsampling runs on that subset.
    colmap_images: write each input frame (at the model's size, which the cameras
      describe) into images/, so COLMAP, nerfstudio or gsplat open the model as is.
    points: where the exported world points come from: "pointmap" (the point head) or
      "depth" (the depth head unprojected with the camera; VGGT reports this branch as
      the more accurate one).
    intrinsics: the cameras' known intrinsics (`known_cameras.KnownIntrinsics`: from
      --intrinsics or --intrinsics-file, in input pixels): mapped through the
      preprocessing once per frame, they replace the predicted ones in every export
      (the unprojected points, cameras.json, COLMAP, transforms.json, GLB, viewer, Rerun).
    colmap_text: write the COLMAP model as .txt files instead of COLMAP's binary ones.
    loop_gap, loop_z: the revisits written to loops.json (`app.revisits`): a retrieved
      frame more than loop_gap frames back, loop_z std above the frame's mean relevance.
    """

    chunk: int = DEFAULT_CHUNK
    conf_percentile: float = DEFAULT_CONF_PERCENTILE
    voxel: float = 0.0
    depth_maps: bool = True
    max_points: int = DEFAULT_MAX_POINTS
    colmap_images: bool = True
    points: str = "pointmap"
    intrinsics: KnownIntrinsics | None = None
    colmap_text: bool = False
    loop_gap: int = DEFAULT_LOOP_GAP
    loop_z: float = DEFAULT_LOOP_Z

    @property
    def point_choice(self) -> sinks.PointChoice:
        return sinks.PointChoice(points=self.points, conf_percentile=self.conf_percentile)


def _path(value) -> Path | None:
    return Path(value) if value is not None else None


@dataclasses.dataclass(frozen=True)
class Run:
    """Everything one run is given.

    source: the frames (`frames.FrameSource`).
    cfg, params: the network and its weights.
    out_dir: where every export goes.
    options: the stream's options (retrieval, memory, dtypes, attention backend).
    capacity: history slots of a new stream (None: the most that fit half of the memory
      this process may use, at most DEFAULT_CAPACITY: `memory_fit.fit_capacity`); with
      `resume_from` it must be None or the saved state's.
    settings: the exports (`OutputSettings`).
    save_state_to: save the state after the last exported frame here (--save-state).
    resume_from: continue the state saved there, from the same input (--resume).
    settings_record: the command's settings, as run.json records them.
    log: where the run's messages go.
    view: a `rvggt_jax.app.viewer.Scene` to feed each finished frame to (from the host
      side of the chunk driver, so the device never waits for it), or None.
    rerun_to: write a Rerun recording of every finished frame here (`app.rerun_log`), or
      stream it to the Rerun viewer at this address (a str `rerun+http://HOST:PORT/proxy`).
    previous: an earlier run's files in `out_dir` (`--overwrite`): removed only once this
      run has finished its first chunk (until then its run.json lists them, so a run that
      dies first leaves them known to the next --overwrite).
    map_from: continue the map saved there from another input (`--map`): this input's
      frames are numbered after the map's, retrieve from its history as from their own,
      and every export is in the map's world frame; a saved state holds both.
    localize_map: localise every frame against the map saved there (`rvggt localize`):
      the map is read, never changed; `options` should be the map's own
      (`state_io.map_options`); no state is saved.
    """

    source: FrameSource
    cfg: ModelConfig
    params: dict
    out_dir: Path
    options: StreamOptions
    capacity: int | None = None
    settings: OutputSettings = OutputSettings()
    save_state_to: Path | None = None
    resume_from: Path | None = None
    settings_record: dict = dataclasses.field(default_factory=dict)
    log: Callable[[str], None] = print
    view: object = None
    rerun_to: Path | str | None = None
    previous: tuple[Path, ...] = ()
    map_from: Path | None = None
    localize_map: Path | None = None

    def __post_init__(self):  # paths as given (str or Path) become Paths, once
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (a frozen dataclass)
        set_("out_dir", Path(self.out_dir))
        set_("previous", tuple(Path(p) for p in self.previous))
        for name in ("save_state_to", "resume_from", "map_from", "localize_map"):
            set_(name, _path(getattr(self, name)))
