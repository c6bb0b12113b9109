"""Checkpoint conversion: read, infer the architecture, map strictly, write.

The source is read one tensor at a time (zip member or memory map) and every target
leaf is produced on its own, so converting the 4.7 GB official file never holds two
full copies of it; the peak is about one stacked leaf.
"""

import json
import math
import mmap
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from rvggt_jax.config import ModelConfig
from rvggt_jax.errors import UserError
from rvggt_jax.params import flatten, param_shapes, unflatten
from rvggt_jax.porting.mapping import BLOCK_STACKS, IDENTITY, skip_reason, target_of
from rvggt_jax.porting.torch_pickle import TorchCheckpoint
from rvggt_jax.reading import open_file, parse_json
from rvggt_jax.safetensors_io import SafetensorsError, SafetensorsFile, write_streaming

FORMAT = "rvggt_jax"
FORMAT_VERSION = "1"
TARGET_DTYPE = np.dtype(np.float32)
_HUGE_PAGE_REQUEST_BYTES = 4 << 20  # numpy's madvise(MADV_HUGEPAGE) threshold
_FLOAT_DTYPES = {"F32", "F16", "BF16", "F64", "float", "half", "bfloat16", "double"}


class ConversionError(ValueError):
    """The checkpoint does not match the model; the message lists both sides."""


def read_checkpoint(path: str | Path) -> TorchCheckpoint | SafetensorsFile:
    """Opens an official `.pth` / `.safetensors` (or our converted) file for lazy reading;
    one that is missing or not a regular file (a folder, a FIFO) is a UserError, checked
    without blocking (`rvggt_jax.reading.check_regular`) before anything opens it."""
    with open_file(path, "weights file") as f:
        magic = f.read(4)
    path = Path(path)
    if magic[:2] == b"PK":
        return TorchCheckpoint(path)
    try:
        return SafetensorsFile(path)
    except SafetensorsError as e:
        detail = str(e).removeprefix(f"{path}: ")
        raise ConversionError(f"{path}: neither a torch zip checkpoint nor a safetensors file ({detail})") from None


def is_converted(source: TorchCheckpoint | SafetensorsFile) -> bool:
    return isinstance(source, SafetensorsFile) and source.metadata.get("format") == FORMAT


def _count(keys, prefix):
    pat = re.compile(rf"^{re.escape(prefix)}\.(\d+)\.")
    return len({int(m[1]) for k in keys if (m := pat.match(k))})


def infer_config(source: TorchCheckpoint | SafetensorsFile, config: ModelConfig | None = None) -> ModelConfig:
    """The architecture implied by the tensor shapes.

    Head counts and the DPT layer indices are not visible in any shape. They take the
    official values when the shapes are those of the official model; otherwise a
    config must be given. A given config is checked against every shape-derived field.
    """
    keys = set(source.keys())
    need = [
        "aggregator.camera_token",
        "aggregator.register_token",
        "aggregator.patch_embed.pos_embed",
        "aggregator.patch_embed.patch_embed.proj.weight",
        "aggregator.frame_blocks.0.attn.q_norm.weight",
        "depth_head.scratch.layer1_rn.weight",
    ] + [f"depth_head.projects.{i}.weight" for i in range(4)]
    missing = [k for k in need if k not in keys]
    if missing:
        raise ConversionError(
            "not a StreamVGGT/VGGT checkpoint: missing "
            + ", ".join(missing[:6])
            + (f" (+{len(missing) - 6} more)" if len(missing) > 6 else "")
        )
    shape = source.shape
    embed = shape("aggregator.camera_token")[-1]
    patch = shape("aggregator.patch_embed.patch_embed.proj.weight")[-1]
    grid = math.isqrt(shape("aggregator.patch_embed.pos_embed")[1] - 1)
    found = {
        "embed_dim": embed,
        "depth": _count(keys, "aggregator.frame_blocks"),
        "num_heads": embed // shape("aggregator.frame_blocks.0.attn.q_norm.weight")[0],
        "vit_dim": shape("aggregator.patch_embed.patch_embed.proj.weight")[0],
        "vit_depth": _count(keys, "aggregator.patch_embed.blocks"),
        "cam_trunk_depth": _count(keys, "camera_head.trunk"),
        "dpt_features": shape("depth_head.scratch.layer1_rn.weight")[0],
        "dpt_out_channels": tuple(shape(f"depth_head.projects.{i}.weight")[0] for i in range(4)),
        "img_size": grid * patch,
        "patch_size": patch,
        "num_register_tokens": shape("aggregator.register_token")[2],
    }
    if config is not None:
        wrong = [
            f"{k}: config {getattr(config, k)} vs checkpoint {v}" for k, v in found.items() if getattr(config, k) != v
        ]
        if wrong:
            raise ConversionError("the config does not match the checkpoint: " + "; ".join(wrong))
        return config
    official = ModelConfig.streamvggt()
    if all(getattr(official, k) == v for k, v in found.items()):
        return official
    raise ConversionError(
        "the checkpoint is not the full-size StreamVGGT (found "
        + ", ".join(f"{k}={v}" for k, v in found.items())
        + "); the DINOv2 and camera-head head counts and the DPT layers are not visible in shapes: "
        "pass a config JSON (--config)"
    )


def plan(source: TorchCheckpoint | SafetensorsFile, cfg: ModelConfig) -> tuple[dict, dict]:
    """Maps every checkpoint key onto the model, checking both sides strictly.

    Returns:
      (sources, targets): sources = {model leaf name: [(checkpoint key, layer index or
      None, transform), ...]}, targets = {model leaf name: shape}.
    Raises:
      ConversionError listing model leaves left unfilled ("-") and checkpoint keys
      left unused ("+"), shape and dtype mismatches.
    """
    targets = flatten(param_shapes(cfg))
    sources = defaultdict(list)
    unused, problems = [], []
    for key in source.keys():
        t = target_of(key)
        if t is None or t.name not in targets:
            if skip_reason(key) is None:
                unused.append(key)
            continue
        want = targets[t.name] if t.index is None else targets[t.name][1:]
        got = t.transform.shape(source.shape(key))
        if got != tuple(want):
            problems.append(f"shape {key}: {source.shape(key)} -> {got}, model {t.name} wants {tuple(want)}")
        if t.index is not None and not 0 <= t.index < targets[t.name][0]:
            unused.append(key)
            continue
        if source.dtype_name(key) not in _FLOAT_DTYPES:
            problems.append(f"dtype {key}: {source.dtype_name(key)} is not a float type")
        sources[t.name].append((key, t.index, t.transform))
    missing = []
    for name, shp in targets.items():
        got = sources.get(name, [])
        if any(name.startswith(s + "/") for s in BLOCK_STACKS.values()):
            idx = sorted(i for _, i, _ in got)
            if idx != list(range(shp[0])):
                lost = sorted(set(range(shp[0])) - set(idx))
                missing.append(f"{name} (layers {lost})" if lost else f"{name} (duplicated layers)")
        elif len(got) != 1:
            missing.append(name if not got else f"{name} (filled {len(got)} times)")
    if missing or unused or problems:
        lines = [f"- {m}" for m in missing] + [f"+ {u}" for u in unused] + [f"! {p}" for p in problems]
        raise ConversionError(
            f"checkpoint does not match the model ({len(missing)} model leaves unfilled, "
            f"{len(unused)} checkpoint keys unused, {len(problems)} mismatches):\n  " + "\n  ".join(lines)
        )
    return dict(sources), targets


def empty_leaf(shape) -> np.ndarray:
    """An uninitialised float32 array; from numpy's huge-page threshold (4 MiB) up, in a
    private anonymous mapping of its own. Not np.empty there: numpy asks the kernel for huge
    pages on large arrays, and where memory is fragmented each first touch then waits for
    compaction (the full model loaded in 10-21 s instead of 4-6 s on a 2-core VM with
    transparent huge pages on "madvise", BENCHMARKS.md). Pre-faulted where Linux can
    (MAP_POPULATE: the kernel maps every page in one call, not one fault a page as the
    copy first touches it; the full model's bfloat16 file loaded in a median 6.3 s instead
    of 7.9 s on a 2-core AVX2 EPYC VM, BENCHMARKS.md)."""
    count = math.prod(shape)
    if count * TARGET_DTYPE.itemsize < _HUGE_PAGE_REQUEST_BYTES:
        return np.empty(shape, TARGET_DTYPE)
    populate = getattr(mmap, "MAP_POPULATE", 0)  # Linux only
    buffer = mmap.mmap(-1, count * TARGET_DTYPE.itemsize, flags=mmap.MAP_PRIVATE | populate)
    return np.frombuffer(buffer, TARGET_DTYPE, count=count).reshape(shape)


def _materialize(source, entries, shape):
    """The float32 leaf of `shape` from its checkpoint tensors: each read in its stored
    dtype and written once, converted and re-laid-out, into the leaf (or its layer)."""
    out = empty_leaf(shape)
    for key, index, tr in entries:
        tr.write_into(source.stored(key), out if index is None else out[index])
    return out


def load_official(path: str | Path, config: ModelConfig | None = None) -> tuple[ModelConfig, dict]:
    """(config, params as a nested NumPy dict) from an official `.pth` / `.safetensors`
    checkpoint or one of our converted files.

    `config` is needed only for official checkpoints of a non-standard size (head
    counts and DPT layers are not visible in shapes); it is checked against every
    shape of an official file and must equal a converted file's own config.
    """
    source = read_checkpoint(path)
    if is_converted(source):
        return load_converted(source, config)
    cfg = infer_config(source, config)
    sources, targets = plan(source, cfg)
    flat = {name: _materialize(source, sources[name], shp) for name, shp in targets.items()}
    return cfg, unflatten(flat)


def load_converted(source: SafetensorsFile, config: ModelConfig | None = None) -> tuple[ModelConfig, dict]:
    """Reads one of our own files: config from metadata, leaves checked against it; a
    given `config` must equal the file's own."""
    if source.metadata.get("version") != FORMAT_VERSION:
        raise ConversionError(f"{source.path}: unsupported {FORMAT} version {source.metadata.get('version')}")
    try:
        cfg = ModelConfig.from_dict(parse_json(source.metadata["config"].encode(), "the config metadata"))
    except KeyError:
        raise ConversionError(f"{source.path}: converted file without its config metadata") from None
    except (ValueError, TypeError, AttributeError, UserError) as e:
        raise ConversionError(f"{source.path}: unreadable config metadata ({e})") from None
    if config is not None and config != cfg:
        wrong = [
            f"{k}: given {v} vs file {cfg.to_dict()[k]}" for k, v in config.to_dict().items() if cfg.to_dict()[k] != v
        ]
        raise ConversionError(f"{source.path}: the given config differs from the file's own: " + "; ".join(wrong))
    targets = flatten(param_shapes(cfg))
    have = set(source.keys())
    missing, extra = sorted(set(targets) - have), sorted(have - set(targets))
    bad = [n for n in targets if n in have and source.shape(n) != tuple(targets[n])]
    if missing or extra or bad:
        lines = [f"- {m}" for m in missing] + [f"+ {e}" for e in extra] + [f"! shape {b}" for b in bad]
        raise ConversionError(f"{source.path}: file does not match its own config:\n  " + "\n  ".join(lines))
    not_float = [n for n in targets if source.dtype_name(n) not in ("F32", "F16", "BF16", "F64")]
    if not_float:
        raise ConversionError(
            f"{source.path}: parameter {not_float[0]} is stored as {source.dtype_name(not_float[0])}, not a float type"
        )
    return cfg, unflatten({n: _materialize(source, [(n, None, IDENTITY)], targets[n]) for n in targets})


class _Progress:
    """Byte-weighted progress on stderr: a redrawn bar on a terminal, 10% lines otherwise."""

    def __init__(self, total_bytes, stream=sys.stderr):
        self.total, self.done, self.stream, self.shown = total_bytes, 0, stream, -1
        self.tty = stream.isatty()

    def __call__(self, nbytes):
        self.done += nbytes
        pct = int(100 * self.done / max(self.total, 1))
        step = pct if self.tty else pct // 10 * 10
        if step == self.shown:
            return
        self.shown = step
        mib = f"{self.done / 2**20:.1f}/{self.total / 2**20:.1f} MiB"
        if self.tty:
            bar = "#" * (30 * pct // 100)
            self.stream.write(f"\r[{bar:<30}] {pct:3d}%  {mib}" + ("\n" if pct >= 100 else ""))
        else:
            self.stream.write(f"converted {step}% ({mib})\n")
        self.stream.flush()


def convert_file(
    src: str | Path, dst: str | Path, config: ModelConfig | None = None, show_progress: bool = True
) -> ModelConfig:
    """Converts an official checkpoint to our `.safetensors` (written atomically).

    Returns the config.
    """
    source = read_checkpoint(src)
    if is_converted(source):
        raise ConversionError(f"{src} is already a converted {FORMAT} file")
    cfg = infer_config(source, config)
    sources, targets = plan(source, cfg)
    names = sorted(targets)
    sizes = {n: int(np.prod(targets[n])) * TARGET_DTYPE.itemsize for n in names}
    progress = _Progress(sum(sizes.values())) if show_progress else None

    def entry(name):
        return (name, tuple(targets[name]), TARGET_DTYPE, lambda: _materialize(source, sources[name], targets[name]))

    skipped = [k for k in source.keys() if target_of(k) is None and skip_reason(k)]
    metadata = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": json.dumps(cfg.to_dict()),
        "source": Path(src).name,
        "skipped_keys": str(len(skipped)),
    }
    write_streaming(
        dst, [entry(n) for n in names], metadata, progress=(lambda n: progress(sizes[n])) if progress else None
    )
    return cfg


def write_converted(
    dst: str | Path, cfg: ModelConfig, params: dict, dtype: np.dtype = TARGET_DTYPE, extra: dict | None = None
) -> None:
    """params (a pytree of `param_shapes(cfg)`) as one of our converted files, atomically,
    every leaf in `dtype` (float32, or float16 / bfloat16 for a smaller file: the loader
    widens them to float32). `extra` is more string metadata (a trained model's record)."""
    flat = {n: np.asarray(a) for n, a in flatten(params).items()}
    targets = flatten(param_shapes(cfg))
    if set(flat) != set(targets) or any(flat[n].shape != tuple(targets[n]) for n in targets):
        raise ConversionError("write_converted: the parameters do not match the config's shapes")
    metadata = {"format": FORMAT, "version": FORMAT_VERSION, "config": json.dumps(cfg.to_dict()), **(extra or {})}
    entries = [(n, flat[n].shape, dtype, lambda a=flat[n]: a.astype(dtype)) for n in sorted(flat)]
    write_streaming(dst, entries, metadata)
