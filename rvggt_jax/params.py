"""Parameters: a plain nested dict of arrays, one entry per official weight.

Naming scheme (paths joined with "/" in saved files). Layer stacks carry a leading
layer axis so the network can `lax.scan` over depth:

  aggregator/camera_token                 [2, 1, C]   copy 0 = frame 0, copy 1 = later frames
  aggregator/register_token               [2, R, C]
  aggregator/patch_embed/proj/{kernel [p, p, 3, C], bias [C]}
  aggregator/patch_embed/cls_token        [C]
  aggregator/patch_embed/pos_embed        [1 + G*G, C]  (G = img_size / patch)
  aggregator/patch_embed/register_tokens  [R, C]
  aggregator/patch_embed/blocks/...       DINOv2 blocks, leading axis vit_depth
  aggregator/patch_embed/norm/{scale, bias}
  aggregator/{frame,global}_blocks/...    leading axis depth, with attn/{q,k}_norm
  camera_head/{token_norm, trunk_norm}/{scale, bias}            [2C]
  camera_head/empty_pose_tokens           [9]
  camera_head/embed_pose/{kernel [9, 2C], bias}
  camera_head/pose_ln_modulation/{kernel [2C, 6C], bias}
  camera_head/pose_branch/{fc1, fc2}/{kernel, bias}
  camera_head/trunk/...                   leading axis cam_trunk_depth, no q/k-norm
  {depth,point}_head/norm, projects/{0..3}, resize_layers/{0,1,3},
      scratch/{layer1..4_rn, refinenet1..4/{out_conv, res_conf_unit1?, res_conf_unit2}/...,
      output_conv1, output_conv2/{0,2}}

A block is {norm1, attn: {qkv, proj, [q_norm, k_norm]}, ls1, norm2, mlp: {fc1, fc2}, ls2};
a linear is {kernel [in, out], bias [out]}; a conv is {kernel [kh, kw, in, out] (HWIO),
bias [out]}; a non-overlapping ConvTranspose is {kernel [in, s, s, out], bias [out]};
a LayerNorm is {scale, bias}. The track head is not part of the model (its checkpoint
keys are skipped by an explicit allow-list in the converter).
"""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax.config import MLP_RATIO, POSE_DIM, ModelConfig

Params = dict[str, Any]  # nested parameter dict (naming scheme above); leaves are arrays


def _ln(d):
    return {"scale": (d,), "bias": (d,)}


def _lin(i, o, bias=True):
    return {"kernel": (i, o), "bias": (o,)} if bias else {"kernel": (i, o)}


def _conv(k, i, o, bias=True):
    p = {"kernel": (k, k, i, o)}
    if bias:
        p["bias"] = (o,)
    return p


def _block(d, qk_norm, head_dim=None):
    attn = {"qkv": _lin(d, 3 * d), "proj": _lin(d, d)}
    if qk_norm:
        attn["q_norm"] = _ln(head_dim)
        attn["k_norm"] = _ln(head_dim)
    return {
        "norm1": _ln(d),
        "attn": attn,
        "ls1": (d,),
        "norm2": _ln(d),
        "mlp": {"fc1": _lin(d, MLP_RATIO * d), "fc2": _lin(MLP_RATIO * d, d)},
        "ls2": (d,),
    }


def _stack(n, tree):
    return jax.tree.map(lambda s: (n,) + s, tree, is_leaf=lambda s: isinstance(s, tuple))


def _dpt(cfg: ModelConfig, output_dim):
    f, oc, cin = cfg.dpt_features, cfg.dpt_out_channels, cfg.cam_dim
    rcu = {"conv1": _conv(3, f, f), "conv2": _conv(3, f, f)}
    refine = {
        f"refinenet{i}": {"out_conv": _conv(1, f, f), "res_conf_unit1": rcu, "res_conf_unit2": rcu} for i in (1, 2, 3)
    }
    refine["refinenet4"] = {"out_conv": _conv(1, f, f), "res_conf_unit2": rcu}
    scratch = {f"layer{i + 1}_rn": _conv(3, oc[i], f, bias=False) for i in range(4)}
    scratch.update(refine)
    scratch["output_conv1"] = _conv(3, f, f // 2)
    scratch["output_conv2"] = {"0": _conv(3, f // 2, 32), "2": _conv(1, 32, output_dim)}
    return {
        "norm": _ln(cin),
        "projects": {str(i): _conv(1, cin, oc[i]) for i in range(4)},
        "resize_layers": {
            "0": {"kernel": (oc[0], 4, 4, oc[0]), "bias": (oc[0],)},
            "1": {"kernel": (oc[1], 2, 2, oc[1]), "bias": (oc[1],)},
            "3": _conv(3, oc[3], oc[3]),
        },
        "scratch": scratch,
    }


def param_shapes(cfg: ModelConfig) -> dict:
    """The parameter tree with a shape tuple at every leaf."""
    c, r, p, g = cfg.embed_dim, cfg.num_register_tokens, cfg.patch_size, cfg.pos_embed_grid
    cd = cfg.cam_dim
    return {
        "aggregator": {
            "camera_token": (2, 1, c),
            "register_token": (2, r, c),
            "patch_embed": {
                "proj": {"kernel": (p, p, 3, cfg.vit_dim), "bias": (cfg.vit_dim,)},
                "cls_token": (cfg.vit_dim,),
                "pos_embed": (1 + g * g, cfg.vit_dim),
                "register_tokens": (r, cfg.vit_dim),
                "blocks": _stack(cfg.vit_depth, _block(cfg.vit_dim, qk_norm=False)),
                "norm": _ln(cfg.vit_dim),
            },
            "frame_blocks": _stack(cfg.depth, _block(c, True, cfg.head_dim)),
            "global_blocks": _stack(cfg.depth, _block(c, True, cfg.head_dim)),
        },
        "camera_head": {
            "token_norm": _ln(cd),
            "trunk_norm": _ln(cd),
            "empty_pose_tokens": (POSE_DIM,),
            "embed_pose": _lin(POSE_DIM, cd),
            "pose_ln_modulation": _lin(cd, 3 * cd),
            "pose_branch": {"fc1": _lin(cd, cd // 2), "fc2": _lin(cd // 2, POSE_DIM)},
            "trunk": _stack(cfg.cam_trunk_depth, _block(cd, qk_norm=False)),
        },
        "depth_head": _dpt(cfg, 2),
        "point_head": _dpt(cfg, 4),
    }


def flatten(tree: dict, sep: str = "/") -> dict:
    """Nested dict -> {"a/b/c": leaf}."""
    out = {}

    def rec(prefix, node):
        if isinstance(node, dict):
            for k, v in node.items():
                rec(f"{prefix}{sep}{k}" if prefix else k, v)
        else:
            out[prefix] = node

    rec("", tree)
    return out


def unflatten(flat: dict, sep="/") -> dict:
    """{"a/b/c": leaf} -> nested dict."""
    tree: dict = {}
    for name, leaf in flat.items():
        node = tree
        *parents, last = name.split(sep)
        for k in parents:
            node = node.setdefault(k, {})
        node[last] = leaf
    return tree


def init_params(cfg: ModelConfig, key: jax.Array, dtype: jnp.dtype = jnp.float32) -> Params:
    """Random parameters (for tests and the demo; they give no meaningful geometry).

    Scales are chosen so that every path visibly moves the outputs: fan-in scaled
    kernels, layer scales of 0.5 and unit-scale special tokens. Runs under
    `jax.eval_shape` for the full-size config without allocating.
    """
    flat = flatten(param_shapes(cfg))
    keys = jax.random.split(key, len(flat))
    # Traced (jit, eval_shape): plain jnp. Concrete: each draw is one compiled normal of a
    # power-of-two length, finished in NumPy, so a model costs a few dozen small compiles
    # instead of several per distinct leaf shape (which dominated the tests' start-up).
    xp = jnp if isinstance(key, jax.core.Tracer) else np
    if xp is np and not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        keys = np.asarray(keys)  # raw uint32 keys, rows read on the host (a device array's rows: a 1 s compile)

    def normal(k, shape):
        if xp is jnp:
            return jax.random.normal(k, shape, dtype)
        n = int(np.prod(shape))
        return np.asarray(jax.random.normal(k, (1 << max(n - 1, 0).bit_length(),), dtype))[:n].reshape(shape)

    out = {}
    for k, (name, shape) in zip(keys, sorted(flat.items())):
        leaf = name.rsplit("/", 1)[-1]
        if leaf == "scale":
            v = xp.ones(shape, dtype)
        elif leaf == "bias":
            v = normal(k, shape) * xp.asarray(0.02, dtype)
        elif leaf in ("ls1", "ls2"):
            v = xp.full(shape, 0.5, dtype)
        elif leaf == "kernel":
            fan_in = 1
            for s in shape[-4:-1] if len(shape) >= 4 else shape[-2:-1]:
                fan_in *= s
            if "resize_layers/0" in name or "resize_layers/1" in name:
                fan_in = shape[-4]  # ConvTranspose [in, s, s, out]
            v = normal(k, shape) / xp.asarray(np.sqrt(float(fan_in)), dtype)
        else:  # tokens and embeddings
            v = normal(k, shape) * xp.asarray(0.5, dtype)
        # A NumPy leaf goes to the device as a transfer: `jnp.asarray` of a host array
        # compiles a program per distinct shape (jax 0.10), dozens for a model.
        out[name] = v if xp is jnp else jax.device_put(v)
    return unflatten(out)


def fingerprint(params: Params) -> str:
    """A hash of every parameter's name, dtype, shape and bytes: what a saved stream
    state records of the model that made it, so a resume with other weights (of the same
    config) is refused. Hashing reads every byte once (about 5 s for the full model)."""
    import hashlib

    digest = hashlib.blake2b(digest_size=16)
    for name, leaf in sorted(flatten(params).items()):
        a = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{name}:{a.dtype}:{a.shape};".encode())
        digest.update(a.view(np.uint8).reshape(-1).data)
    return digest.hexdigest()
