"""Saving and restoring a stream state (`--save-state` / `--resume`).

The file is an .npz: one array per state leaf (named by its pytree path; bfloat16
stored as its uint16 bits) plus `__meta__`, a JSON string with the model config, the
stream options, the image size and capacity, which a resume must match.
"""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax import reading
from rvggt_jax.app import UserError
from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.files import atomic_write, npz_bytes
from rvggt_jax.state import StreamState, init_state

FORMAT = "rvggt_jax-state-1"


def _names(state):
    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(state)[0]]


def save_state(path: Path, state: StreamState, meta: dict) -> None:
    arrays = {}
    for name, leaf in zip(_names(state), jax.tree.leaves(state)):
        a = np.asarray(leaf)
        arrays[name] = a.view(np.uint16) if a.dtype == jnp.bfloat16 else a
    arrays["__meta__"] = np.asarray(json.dumps({"format": FORMAT, **meta}))
    atomic_write(Path(path), npz_bytes(arrays))


def _open(path: Path):
    """The archive and its meta; a UserError line if it is no saved state. The file is
    opened once (`reading.open_file`: a regular file, recorded as an input) and read from
    that descriptor, so a --save-state of the same name replaces it by a rename without
    touching what this run reads."""
    f = reading.open_file(path, "the saved state")
    if f.read(4) != b"PK\x03\x04":  # an .npz is a zip archive
        f.close()
        raise UserError(f"{path} is not a saved rvggt state (not an .npz archive)")
    f.seek(0)
    try:
        data = np.load(f, allow_pickle=False)
        meta = json.loads(str(data["__meta__"]))
    except Exception as e:  # noqa: BLE001 - zero bytes, truncated zip, CRC, not an npz: all "not a state"
        f.close()
        detail = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{path} is not a saved rvggt state ({detail})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise UserError(f"{path} is not a saved rvggt state")
    return data, meta


def map_options(path: Path, attention: str = "auto") -> StreamOptions:
    """The stream options a saved map was made with (`rvggt localize` streams with them),
    with `attention` (how it is computed, not what) as asked."""
    _, meta = _open(path)
    try:
        options = StreamOptions.from_dict(meta["stream_options"])
    except KeyError:
        raise UserError(f"{path} was saved by an older rvggt without its stream options; save the map again") from None
    except (TypeError, ValueError) as e:
        raise UserError(f"{path}: unreadable stream options ({e})") from None
    return dataclasses.replace(options, attention=attention)


def load_state(path: Path, cfg: ModelConfig, expect: dict) -> tuple[StreamState, dict]:
    """Restores a state saved by `save_state`, checking it belongs to this run.

    `expect` holds the meta fields that must be equal (config, options, image size...).
    """
    data, meta = _open(path)
    for key, value in expect.items():
        if key == "weights" and meta.get(key) != value:
            raise UserError(f"{path} was saved with other weights (fingerprint {meta.get(key)} vs {value})")
        if meta.get(key) != value:
            raise UserError(f"{path} was saved with another {key} ({meta.get(key)} vs {value})")
    try:
        image_hw = tuple(int(v) for v in meta["image_hw"])
        capacity = int(meta["capacity"])
        if len(image_hw) != 2 or min(image_hw) <= 0 or capacity <= 0:
            raise ValueError("image_hw or capacity out of range")
        template = jax.eval_shape(lambda: init_state(cfg, image_hw, capacity, jnp.dtype(meta["kv_dtype"])))
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{path}: unreadable state description ({e})") from None
    leaves = []
    for name, t in zip(_names(template), jax.tree.leaves(template)):
        if name not in data.files:
            raise UserError(f"{path}: missing state field {name}")
        try:
            a = data[name]
        except Exception as e:  # noqa: BLE001 - a damaged member of the archive
            raise UserError(f"{path}: cannot read state field {name} ({e})") from None
        a = a.view(jnp.bfloat16) if t.dtype == jnp.bfloat16 else a.astype(t.dtype)
        if a.shape != t.shape:
            raise UserError(f"{path}: field {name} has shape {a.shape}, expected {t.shape}")
        leaves.append(a)
    counts = {name: a for name, a in zip(_names(template), leaves) if name.endswith("num_frames")}
    for name, a in counts.items():  # a forged count would stream the input again on top of the state
        if int(a) < 0 or int(a) != meta.get("frames", int(a)):
            raise UserError(f"{path}: damaged state ({name} is {int(a)}, the record says {meta.get('frames')} frames)")
    leaves = jax.device_put(leaves)  # one transfer per leaf, no program compiled per shape
    return jax.tree.unflatten(jax.tree.structure(template), leaves), meta
