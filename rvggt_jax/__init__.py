"""rvggt_jax: streaming 3D reconstruction (StreamVGGT / RetrieveVGGT) in pure-functional JAX."""

from rvggt_jax.checkpoint import load
from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.driver import stream_chunks
from rvggt_jax.many_streams import local_streams, stream_batch
from rvggt_jax.params import init_params
from rvggt_jax.pose import camera_to_world, extrinsics, intrinsics
from rvggt_jax.state import StreamState, init_state
from rvggt_jax.stream import CapacityError, FrameOutputs, localize, step, stream

__version__ = "0.1.0"

__all__ = [
    "localize",
    "CapacityError",
    "FrameOutputs",
    "ModelConfig",
    "camera_to_world",
    "extrinsics",
    "intrinsics",
    "load",
    "local_streams",
    "StreamOptions",
    "StreamState",
    "init_params",
    "init_state",
    "step",
    "stream",
    "stream_batch",
    "stream_chunks",
]
