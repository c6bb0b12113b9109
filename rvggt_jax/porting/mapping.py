"""The declarative key table: official StreamVGGT state-dict key -> rvggt_jax leaf.

Each rule says which target leaf a checkpoint tensor fills and how its layout changes.
Layer stacks ("...blocks.{i}...") fill index i of a target leaf that has a leading
layer axis. Keys in SKIPPED are known and deliberately not loaded.
"""

import re
from collections.abc import Callable
from dataclasses import dataclass

import ml_dtypes
import numpy as np


@dataclass(frozen=True)
class Transform:
    """A layout change, applied to the data and (without reading data) to the shape.

    `write(a, out)` writes the changed `a` into `out` (float32, preallocated) in one pass,
    converting the dtype as it copies; the default copies `apply(a)`, a view for the
    axis permutations."""

    name: str
    apply: Callable[[np.ndarray], np.ndarray]
    shape: Callable[[tuple], tuple]
    write: Callable[[np.ndarray, np.ndarray], None] | None = None

    def write_into(self, a: np.ndarray, out: np.ndarray) -> None:
        (self.write or (lambda a, out: np.copyto(out, self.apply(a), casting="same_kind")))(a, out)


_BFLOAT16 = np.dtype(ml_dtypes.bfloat16)


def write_transposed(a: np.ndarray, out: np.ndarray, band: int = 64) -> None:
    """out [n, m] = a.T for a [m, n] (any float dtype into out's), written in bands of
    `band` columns: numpy's whole transposed copy walks one of the two arrays a row of
    the other apart and runs several times slower on the large matrices of the full model."""
    if a.dtype == _BFLOAT16 and out.dtype == np.float32:
        # bfloat16 is float32's upper half: a shift of the bits is the exact conversion (all
        # 65536 patterns, NaNs included) and runs twice as fast as the cast through a
        # transposed view (BENCHMARKS.md, "Loading the full checkpoint").
        a, out = a.view(np.uint16), out.view(np.uint32)
        for i in range(0, a.shape[0], band):
            np.left_shift(a[i : i + band].T, 16, out=out[:, i : i + band], dtype=np.uint32)
        return
    for i in range(0, a.shape[0], band):
        np.copyto(out[:, i : i + band], a[i : i + band].T, casting="same_kind")


def _write_linear(a: np.ndarray, out: np.ndarray) -> None:
    if a.ndim == 2:
        write_transposed(a, out)
    else:
        np.copyto(out, a.T, casting="same_kind")


IDENTITY = Transform("identity", lambda a: a, lambda s: tuple(s))
# torch Linear [out, in] -> kernel [in, out]
LINEAR = Transform("linear_transpose", lambda a: a.T, lambda s: tuple(s[::-1]), _write_linear)
# torch Conv2d [out, in, kh, kw] -> HWIO [kh, kw, in, out]
CONV = Transform("conv_oihw_to_hwio", lambda a: a.transpose(2, 3, 1, 0), lambda s: (s[2], s[3], s[1], s[0]))
# torch ConvTranspose2d [in, out, kh, kw] -> [in, kh, kw, out]
CONV_T = Transform("convT_iohw_to_ihwo", lambda a: a.transpose(0, 2, 3, 1), lambda s: (s[0], s[2], s[3], s[1]))


def drop_leading(n: int) -> Transform:
    """Removes n leading unit axes (the official tokens carry a batch/sequence axis)."""

    def shape(s):
        if any(d != 1 for d in s[:n]):
            return tuple(s)  # not unit axes: left as is so the shape check reports it
        return tuple(s[n:])

    return Transform(f"drop_leading_{n}", lambda a: a.reshape(shape(a.shape)), shape)


def _ln(torch_name, ours):
    return [(f"{torch_name}.weight", f"{ours}/scale", IDENTITY), (f"{torch_name}.bias", f"{ours}/bias", IDENTITY)]


def _linear(torch_name, ours, bias=True):
    rules = [(f"{torch_name}.weight", f"{ours}/kernel", LINEAR)]
    return rules + ([(f"{torch_name}.bias", f"{ours}/bias", IDENTITY)] if bias else [])


def _conv(torch_name, ours, bias=True, transform=CONV):
    rules = [(f"{torch_name}.weight", f"{ours}/kernel", transform)]
    return rules + ([(f"{torch_name}.bias", f"{ours}/bias", IDENTITY)] if bias else [])


# Inside one transformer block (the same for DINOv2, aggregator and camera trunk).
BLOCK_RULES = (
    _ln("norm1", "norm1")
    + _linear("attn.qkv", "attn/qkv")
    + _linear("attn.proj", "attn/proj")
    + _ln("attn.q_norm", "attn/q_norm")
    + _ln("attn.k_norm", "attn/k_norm")
    + [("ls1.gamma", "ls1", IDENTITY), ("ls2.gamma", "ls2", IDENTITY)]
    + _ln("norm2", "norm2")
    + _linear("mlp.fc1", "mlp/fc1")
    + _linear("mlp.fc2", "mlp/fc2")
)

# torch prefix of a ModuleList of blocks -> our stacked subtree.
BLOCK_STACKS = {
    "aggregator.patch_embed.blocks": "aggregator/patch_embed/blocks",
    "aggregator.frame_blocks": "aggregator/frame_blocks",
    "aggregator.global_blocks": "aggregator/global_blocks",
    "camera_head.trunk": "camera_head/trunk",
}


def _dpt_rules(head):
    rules = _ln(f"{head}.norm", f"{head}/norm")
    for i in range(4):
        rules += _conv(f"{head}.projects.{i}", f"{head}/projects/{i}")
    rules += _conv(f"{head}.resize_layers.0", f"{head}/resize_layers/0", transform=CONV_T)
    rules += _conv(f"{head}.resize_layers.1", f"{head}/resize_layers/1", transform=CONV_T)
    rules += _conv(f"{head}.resize_layers.3", f"{head}/resize_layers/3")
    s, o = f"{head}.scratch", f"{head}/scratch"
    for i in range(1, 5):
        rules += _conv(f"{s}.layer{i}_rn", f"{o}/layer{i}_rn", bias=False)
        rules += _conv(f"{s}.refinenet{i}.out_conv", f"{o}/refinenet{i}/out_conv")
        for unit in (1, 2) if i < 4 else (2,):
            for c in (1, 2):
                rules += _conv(
                    f"{s}.refinenet{i}.resConfUnit{unit}.conv{c}", f"{o}/refinenet{i}/res_conf_unit{unit}/conv{c}"
                )
    rules += _conv(f"{s}.output_conv1", f"{o}/output_conv1")
    rules += _conv(f"{s}.output_conv2.0", f"{o}/output_conv2/0")
    rules += _conv(f"{s}.output_conv2.2", f"{o}/output_conv2/2")
    return rules


SINGLE_RULES = (
    [
        ("aggregator.camera_token", "aggregator/camera_token", drop_leading(1)),
        ("aggregator.register_token", "aggregator/register_token", drop_leading(1)),
        ("aggregator.patch_embed.cls_token", "aggregator/patch_embed/cls_token", drop_leading(2)),
        ("aggregator.patch_embed.pos_embed", "aggregator/patch_embed/pos_embed", drop_leading(1)),
        ("aggregator.patch_embed.register_tokens", "aggregator/patch_embed/register_tokens", drop_leading(1)),
        ("camera_head.empty_pose_tokens", "camera_head/empty_pose_tokens", drop_leading(2)),
    ]
    + _conv("aggregator.patch_embed.patch_embed.proj", "aggregator/patch_embed/proj")
    + _ln("aggregator.patch_embed.norm", "aggregator/patch_embed/norm")
    + _ln("camera_head.token_norm", "camera_head/token_norm")
    + _ln("camera_head.trunk_norm", "camera_head/trunk_norm")
    + _linear("camera_head.embed_pose", "camera_head/embed_pose")
    + _linear("camera_head.poseLN_modulation.1", "camera_head/pose_ln_modulation")
    + _linear("camera_head.pose_branch.fc1", "camera_head/pose_branch/fc1")
    + _linear("camera_head.pose_branch.fc2", "camera_head/pose_branch/fc2")
    + _dpt_rules("depth_head")
    + _dpt_rules("point_head")
)

# Known checkpoint keys that are not part of the model, with the reason.
SKIPPED = {
    r"^track_head\.": "track head: never run by the published evaluation (no output of ours reads it)",
    r"^aggregator\.patch_embed\.mask_token$": "DINOv2 mask token: training-only",
}

_SINGLE = {k: (t, tr) for k, t, tr in SINGLE_RULES}
_BLOCK = {k: (t, tr) for k, t, tr in BLOCK_RULES}
_STACK_RE = re.compile(r"^(?P<prefix>.+?)\.(?P<i>\d+)\.(?P<rest>.+)$")


@dataclass(frozen=True)
class Target:
    """Where a checkpoint tensor goes."""

    name: str  # our flat leaf name
    index: int | None  # layer index within a stacked leaf, None for a plain leaf
    transform: Transform


def target_of(key: str) -> Target | None:
    """The target of an official key, or None if the key is unknown."""
    if key in _SINGLE:
        name, tr = _SINGLE[key]
        return Target(name, None, tr)
    m = _STACK_RE.match(key)
    if m and m["prefix"] in BLOCK_STACKS and m["rest"] in _BLOCK:
        name, tr = _BLOCK[m["rest"]]
        return Target(f"{BLOCK_STACKS[m['prefix']]}/{name}", int(m["i"]), tr)
    return None


def skip_reason(key: str) -> str | None:
    for pattern, why in SKIPPED.items():
        if re.search(pattern, key):
            return why
    return None
