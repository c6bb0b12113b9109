"""Model configuration: the StreamVGGT architecture as a frozen, hashable dataclass.

A `ModelConfig` is static under `jax.jit` (it is hashable), so every shape in the
network is a Python int derived from it. Two sources: the full-size preset
`ModelConfig.streamvggt()` and the JSON format of the reference fixtures
(`tiny_config.json`, see `from_json`).
"""

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, get_args

from rvggt_jax.attention_backends import BACKEND_TABLE
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.spatial import SpatialConfig

# Fixed architectural facts of StreamVGGT that no checkpoint changes.
MLP_RATIO = 4
POSE_DIM = 9  # absT (3) + quaternion xyzw (4) + FoV h, w (2)
CAMERA_ITERATIONS = 4  # refinement iterations of the camera head
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture hyper-parameters.

    Attributes:
      embed_dim: aggregator token width C (equal to the DINOv2 width).
      depth: number of frame blocks (= number of global blocks).
      num_heads: aggregator attention heads.
      vit_dim, vit_depth, vit_heads: DINOv2 patch-embed ViT width, blocks, heads.
      cam_trunk_depth, cam_heads: camera-head trunk blocks (width 2C) and heads.
      dpt_features: DPT fusion width F.
      dpt_out_channels: the 4 projection widths of the DPT heads.
      dpt_layers: the 4 aggregator layers the DPT heads read.
      img_size: DINOv2 pretraining image size (its pos_embed grid is img_size/patch).
      patch_size: patch side in pixels.
      num_register_tokens: register tokens (DINOv2 and aggregator alike).
    """

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    vit_dim: int = 1024
    vit_depth: int = 24
    vit_heads: int = 16
    cam_trunk_depth: int = 4
    cam_heads: int = 16
    dpt_features: int = 256
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    dpt_layers: tuple[int, int, int, int] = (4, 11, 17, 23)
    img_size: int = 518
    patch_size: int = 14
    num_register_tokens: int = 4

    def __post_init__(self):
        problems = []
        if self.vit_dim != self.embed_dim:
            problems.append(f"vit_dim {self.vit_dim} != embed_dim {self.embed_dim}")
        for name, dim, heads in (
            ("embed_dim/num_heads", self.embed_dim, self.num_heads),
            ("vit_dim/vit_heads", self.vit_dim, self.vit_heads),
            ("2*embed_dim/cam_heads", 2 * self.embed_dim, self.cam_heads),
        ):
            if heads <= 0 or dim % heads:
                problems.append(f"{name} = {dim}/{heads} is not an integer")
        if (self.embed_dim // max(self.num_heads, 1)) % 4:
            problems.append("aggregator head_dim must be a multiple of 4 (2D RoPE)")
        if len(self.dpt_out_channels) != 4 or len(self.dpt_layers) != 4:
            problems.append("dpt_out_channels and dpt_layers need 4 entries each")
        if any(not 0 <= layer < self.depth for layer in self.dpt_layers):
            problems.append(f"dpt_layers {self.dpt_layers} outside [0, {self.depth})")
        if self.img_size % self.patch_size:
            problems.append("img_size must be a multiple of patch_size")
        if problems:
            raise ValueError("invalid ModelConfig: " + "; ".join(problems))

    # ---- derived sizes -------------------------------------------------
    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def cam_dim(self) -> int:
        """Camera-head width: frame and global tokens concatenated."""
        return 2 * self.embed_dim

    @property
    def cam_head_dim(self) -> int:
        return self.cam_dim // self.cam_heads

    @property
    def num_special_tokens(self) -> int:
        """Camera token + register tokens in front of the patch tokens."""
        return 1 + self.num_register_tokens

    @property
    def pos_embed_grid(self) -> int:
        return self.img_size // self.patch_size

    def tokens_per_frame(self, height: int, width: int) -> int:
        """P = special tokens + patches for an H x W image."""
        return self.num_special_tokens + (height // self.patch_size) * (width // self.patch_size)

    def check_image_size(self, height: int, width: int) -> None:
        if height <= 0 or width <= 0 or height % self.patch_size or width % self.patch_size:
            raise ValueError(f"image size {height}x{width} must be positive multiples of {self.patch_size}")

    # ---- presets and serialisation ---------------------------------------
    @classmethod
    def streamvggt(cls) -> "ModelConfig":
        """The published StreamVGGT (and VGGT-1B) architecture."""
        return cls()

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """Builds a config from the fixture JSON keys (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown config keys: {unknown}")
        kw = dict(d)
        is_int = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
        for key, value in kw.items():
            if key in ("dpt_out_channels", "dpt_layers"):
                if not (isinstance(value, list | tuple) and all(is_int(v) for v in value)):
                    raise ValueError(f"config key {key} must be a list of 4 integers, got {value!r}")
                kw[key] = tuple(value)
            elif not is_int(value) or value <= 0 and key != "num_register_tokens" or value < 0:
                raise ValueError(f"config key {key} must be a positive integer, got {value!r}")
        return cls(**kw)

    @classmethod
    def from_json(cls, path: str | Path) -> "ModelConfig":
        return config_from_file(path)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["dpt_out_channels"] = list(self.dpt_out_channels)
        d["dpt_layers"] = list(self.dpt_layers)
        return d


# ---- the tool's defaults: the CLI's flags, their help strings, the library's
# `OutputSettings` and the evaluation runner read them from here.
# History slots of a new stream when none are asked for (--capacity): about 102 MB a
# slot at 518x392 in bfloat16, 204 MB in float32.
DEFAULT_CAPACITY = 128
DEFAULT_CHUNK = 8  # frames per compiled scan call of `rvggt reconstruct` / `batch` on files (--chunk)
LIVE_CHUNK = 1  # a live source's: each frame's outputs as soon as it is done (latency, not throughput)
EVAL_CHUNK = 16  # the evaluation runner's (long sequences, throughput only)
DEFAULT_WIDTH = 518  # model input width (--size): the official preprocessing's
DEFAULT_CONF_PERCENTILE = 50.0  # per frame, points kept above this confidence percentile (--conf)
DEFAULT_MAX_POINTS = 5_000_000  # cap of the exported point cloud (--max-points)
DEFAULT_LOOP_GAP = 30  # a revisit's match lies more than this many frames back (--loop-gap)
DEFAULT_LOOP_Z = 2.0  # and stands this many std above the frame's mean relevance (--loop-z)
DEFAULT_MAX_TURN = 90.0  # degrees no training clip frame is turned from its first (rvggt train --max-turn)

Dtype = Literal["float32", "bfloat16"]
DTYPES: tuple[str, ...] = get_args(Dtype)
# How the K/V cache is stored (`rvggt_jax.kv_layout`): a float dtype, or int8 with a
# float32 scale per cached token and head.
CacheDtype = Literal["float32", "bfloat16", "int8"]
CACHE_DTYPES: tuple[str, ...] = get_args(CacheDtype)
# The history attention's backends (`rvggt_jax.attention_backends` describes each,
# `rvggt_jax.nn.history_attention` computes each), and the option that names one or
# "auto" (measured: `rvggt_jax.attention_choice`).
Backend = Literal[
    "xla", "blocked", "cpu-flash", "cudnn", "dpa", "pallas", "splash", "pallas-interpret", "splash-interpret"
]
BACKENDS: tuple[str, ...] = tuple(b.name for b in BACKEND_TABLE)
assert BACKENDS == get_args(Backend), "config.Backend and attention_backends.BACKEND_TABLE name the same backends"
Attention = Literal["auto", Backend]
ATTENTION: tuple[str, ...] = get_args(Attention)


@dataclasses.dataclass(frozen=True)
class StreamOptions:
    """How a stream is computed (static under jit).

    Attributes:
      dtype: "float32" (default, exact parity) or "bfloat16": aggregator matmuls and
        the stored K/V in bf16; LayerNorm statistics, softmax, the residual stream and
        the heads stay float32 (as the official bf16 autocast runs).
      retrieval: which history frames each frame attends to (default: the paper's
        reconstruction setting, Segment Sampling with budget 48 = anchor 1 + top_k 47
        and threshold mean+0.3std; `RetrievalConfig(policy="full")` is StreamVGGT).
      spatial: the pose-aware memory (grouping always runs; the periodic compression
        only with `pose_aware=True`, as in the official code).
      bounded: when every slot is live, make room (region thinning, else the oldest
        non-anchor frame of the most populated region) instead of failing: streams of
        any length in constant memory.
      attention: the global blocks' history attention (`rvggt_jax.nn.history_attention`):
        "xla" (reference, materialised logits), "blocked" (online softmax over blocks of
        history frames), "cpu-flash" (the same as one C++ kernel, CPU, built on first
        use), "cudnn" (fused kernel, NVIDIA GPU, bfloat16), "dpa" (the cudnn call on XLA),
        "pallas" / "splash" (Pallas kernels, GPU / TPU) or "auto" (the measured best for
        the platform it runs on).
      cache_dtype: how the history's K/V are stored, independent of `dtype`: None (the
        default: in `dtype`, as before), "float32", "bfloat16" or "int8" (a float32
        scale per cached token and head; dequantised as the attention reads the selected
        frames, never the whole cache). The retrieval descriptors stay float32 whatever
        it is.
    """

    dtype: Dtype = "float32"
    retrieval: RetrievalConfig = RetrievalConfig()
    spatial: SpatialConfig = SpatialConfig()
    bounded: bool = False
    attention: Attention = "auto"
    cache_dtype: CacheDtype | None = None

    def __post_init__(self):
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        if self.cache_dtype is not None and self.cache_dtype not in CACHE_DTYPES:
            raise ValueError(f"cache_dtype must be one of {CACHE_DTYPES}, got {self.cache_dtype!r}")
        if self.attention not in ATTENTION:
            raise ValueError(f"attention must be one of {ATTENTION}, got {self.attention!r}")

    @property
    def kv_dtype(self) -> str:
        """The cache's storage dtype: `cache_dtype`, else the compute dtype."""
        return self.cache_dtype or self.dtype

    def to_dict(self) -> dict[str, Any]:
        """JSON values (a saved state keeps them: `rvggt localize` streams as its map did)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "StreamOptions":
        """The options `to_dict` wrote (a wrong key or value is a ValueError or TypeError)."""
        return cls(
            **{
                **d,
                "retrieval": RetrievalConfig(**d.get("retrieval", {})),
                "spatial": SpatialConfig(**d.get("spatial", {})),
            }
        )


MAX_CONFIG_BYTES = 1 << 20  # a model config is a few hundred bytes


def config_from_file(path: str | Path) -> ModelConfig:
    """A `ModelConfig` from a JSON file, read through `rvggt_jax.reading` (bounded; a FIFO
    or device is refused, never waited on); every problem is a one-line ValueError naming
    the file (missing, not a regular file, not JSON, not an object, wrong keys or value types)."""
    from rvggt_jax import reading
    from rvggt_jax.errors import UserError

    path = Path(path)
    try:
        d = reading.read_json(path, "config file", max_bytes=MAX_CONFIG_BYTES)
    except UserError as e:
        raise ValueError(str(e)) from None
    if not isinstance(d, dict):
        raise ValueError(f"config file {path} must hold a JSON object, got {type(d).__name__}")
    try:
        return ModelConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise ValueError(f"config file {path}: {e}") from None
