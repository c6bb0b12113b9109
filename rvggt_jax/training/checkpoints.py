"""Training checkpoints: parameters, optimiser state and the step, in one atomic file.

`checkpoint.npz` holds `step`, every parameter as `params/<name>`, every optimiser leaf
as `opt/<i>` (in `jax.tree.leaves` order of a freshly initialised optimiser, whose
structure is a function of the config and the parameters' shapes) and `meta` (JSON: the
model config, the training config, the data). The data position is the step: which
clips a step reads depends on its number only. Written through `rvggt_jax.files` (a
temporary renamed into place), so a kill leaves the previous checkpoint whole.
"""

import json
from pathlib import Path

import jax
import numpy as np

from rvggt_jax import files, reading
from rvggt_jax.errors import UserError
from rvggt_jax.params import flatten, unflatten
from rvggt_jax.training.trainer import TrainState


def save(path: str | Path, state: TrainState, meta: dict) -> None:
    """state (gathered to the host) and meta into `path`, atomically."""
    host = jax.device_get(state)
    arrays = {"step": np.asarray(host.step, np.int64), "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    arrays.update({f"params/{k}": np.asarray(v) for k, v in flatten(host.params).items()})
    arrays.update({f"opt/{i}": np.asarray(v) for i, v in enumerate(jax.tree.leaves(host.opt_state))})
    files.atomic_write(path, files.npz_bytes(arrays))


def read_meta(path: str | Path) -> dict:
    return _open(path)[1]


def _open(path):
    data = np.load(reading.open_file(path, "checkpoint"), allow_pickle=False)
    try:
        meta = json.loads(bytes(data["meta"]).decode())
    except (KeyError, ValueError) as e:
        raise UserError(f"{path}: not a training checkpoint of rvggt train ({e})") from None
    return data, meta


def load(path: str | Path, like: TrainState) -> tuple[TrainState, dict]:
    """The state saved in `path`, shaped as `like` (a fresh state of the same config);
    any missing, extra or reshaped leaf is a one-line error."""
    data, meta = _open(path)
    names = flatten(like.params)
    params = {}
    for name, leaf in names.items():
        key = f"params/{name}"
        if key not in data or data[key].shape != leaf.shape:
            raise UserError(f"{path}: parameter {name} missing or of another shape than this model's")
        params[name] = data[key].astype(leaf.dtype)
    leaves, treedef = jax.tree.flatten(like.opt_state)
    count = sum(1 for k in data.files if k.startswith("opt/"))
    if count != len(leaves):
        raise UserError(f"{path}: {count} optimiser leaves, this optimiser has {len(leaves)} (another config?)")
    opt = [np.asarray(data[f"opt/{i}"]).astype(np.asarray(leaf).dtype) for i, leaf in enumerate(leaves)]
    state = TrainState(np.int32(data["step"]), unflatten(params), jax.tree.unflatten(treedef, opt))
    return state, meta
