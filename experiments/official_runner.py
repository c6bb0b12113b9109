"""Runs the official PyTorch StreamVGGT/RetrieveVGGT code for the side-by-side benchmark.

Invoked by `experiments/bench_speed.py` in its own process (any Python with torch), with
the path of a checkout of the official RetrieveVGGT repository that the user provides;
nothing of it is vendored. Two modes:

  init: build the official model at our config with seeded random weights and save its
        state dict as .safetensors (official key names), so both sides share weights;
  checkpoint: the official full-size class `StreamVGGT()` (track head included) with
        seeded random weights, saved by `torch.save` as the official `.pth` is
        (--config is not read; the benchmark of the full model through the tool uses it);
  run:  stream the frames through the official `inference()` (optionally with
        query-driven retrieval) and save per-frame wall times and outputs.
"""

import argparse
import json
import sys
import time
import types
from functools import partial
from pathlib import Path

import numpy as np


def import_official(checkout: Path) -> types.ModuleType:
    """Puts the checkout's `src/` on the path. The network imports two hub-only names
    (`huggingface_hub.PyTorchModelHubMixin`, `transformers.file_utils.ModelOutput`) that
    inference never uses; when those packages are absent, empty stand-ins are used."""
    src = Path(checkout) / "src"
    if not (src / "streamvggt" / "models" / "streamvggt.py").is_file():
        raise SystemExit(f"error: {checkout} is not a RetrieveVGGT checkout (no src/streamvggt/models/streamvggt.py)")
    try:
        import huggingface_hub  # noqa: F401
    except ImportError:
        sys.modules["huggingface_hub"] = types.SimpleNamespace(PyTorchModelHubMixin=object)
    try:
        import transformers.file_utils  # noqa: F401
    except ImportError:
        sys.modules["transformers"] = types.ModuleType("transformers")
        sys.modules["transformers.file_utils"] = types.SimpleNamespace(ModelOutput=type("ModelOutput", (), {}))
    sys.path.insert(0, str(src))


def build_model(cfg: dict):  # -> the official torch StreamVGGT module (torch is not imported here)
    """The official modules at our config (no track head)."""
    import torch.nn as nn
    from streamvggt.heads.camera_head import CameraHead
    from streamvggt.heads.dpt_head import DPTHead
    from streamvggt.layers.attention import MemEffAttention
    from streamvggt.layers.block import Block
    from streamvggt.layers.vision_transformer import DinoVisionTransformer
    from streamvggt.models.aggregator import Aggregator
    from streamvggt.models.streamvggt import StreamVGGT

    c = cfg["embed_dim"]
    agg = Aggregator(
        img_size=cfg["img_size"],
        patch_size=cfg["patch_size"],
        embed_dim=c,
        depth=cfg["depth"],
        num_heads=cfg["num_heads"],
        num_register_tokens=cfg["num_register_tokens"],
        patch_embed="conv",
    )
    agg.patch_embed = DinoVisionTransformer(
        img_size=cfg["img_size"],
        patch_size=cfg["patch_size"],
        embed_dim=cfg["vit_dim"],
        depth=cfg["vit_depth"],
        num_heads=cfg["vit_heads"],
        mlp_ratio=4,
        block_fn=partial(Block, attn_class=MemEffAttention),
        num_register_tokens=cfg["num_register_tokens"],
        interpolate_antialias=True,
        interpolate_offset=0.0,
        block_chunks=0,
        init_values=1.0,
    )
    agg.patch_embed.mask_token.requires_grad_(False)
    model = StreamVGGT.__new__(StreamVGGT)
    nn.Module.__init__(model)
    model.aggregator = agg
    model.camera_head = CameraHead(dim_in=2 * c, trunk_depth=cfg["cam_trunk_depth"], num_heads=cfg["cam_heads"])
    dpt = dict(
        dim_in=2 * c,
        features=cfg["dpt_features"],
        out_channels=list(cfg["dpt_out_channels"]),
        intermediate_layer_idx=list(cfg["dpt_layers"]),
    )
    model.point_head = DPTHead(output_dim=4, activation="inv_log", conf_activation="expp1", **dpt)
    model.depth_head = DPTHead(output_dim=2, activation="exp", conf_activation="expp1", **dpt)
    model.track_head = None
    return model.eval()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("init", "checkpoint", "run"))
    ap.add_argument("--checkout", required=True)
    ap.add_argument("--config", default=None, help="our model config JSON (init, run)")
    ap.add_argument("--weights", required=True)
    ap.add_argument("--frames", help="npz with frames [T, 3, H, W] (run)")
    ap.add_argument("--out", help="npz of outputs and per-frame times (run)")
    ap.add_argument("--policy", default="segment", choices=("segment", "topk", "full"))
    ap.add_argument("--top-k", type=int, default=47)
    ap.add_argument("--anchor", type=int, default=1)
    ap.add_argument("--threshold", default="mean+0.3std")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--dump-layers",
        action="store_true",
        help="run: also save every aggregator layer's tokens per frame (layer_tokens [T, L, P, 2C], for "
        "python -m rvggt_jax.parity layers)",
    )
    args = ap.parse_args(argv)
    import torch

    import_official(Path(args.checkout))
    torch.manual_seed(args.seed)
    if args.mode == "checkpoint":
        from streamvggt.models.streamvggt import StreamVGGT

        torch.save(StreamVGGT().state_dict(), args.weights)
        return 0
    if args.config is None:
        ap.error(f"{args.mode} needs --config")
    cfg = json.loads(Path(args.config).read_text())
    model = build_model(cfg)
    if args.mode == "init":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, args.weights)
        return 0
    from safetensors.torch import load_file

    model.load_state_dict(load_file(args.weights), strict=True)
    if args.policy != "full":
        model.aggregator.enable_query_driven(
            top_k_frames=args.top_k,
            anchor_frames=args.anchor,
            use_segment_sampling=args.policy == "segment",
            segment_threshold_mode=args.threshold,
        )
    frames = torch.from_numpy(np.load(args.frames)["frames"])
    layers = []  # per frame: the aggregator's output list, L tensors [1, 1, P, 2C]
    if args.dump_layers:
        model.aggregator.register_forward_hook(
            lambda module, inputs, output: layers.append(np.stack([t[0, -1].numpy() for t in output[0]]))
        )
    stamps = []
    with torch.no_grad():
        t0 = time.perf_counter()
        out = model.inference(
            [{"img": f[None]} for f in frames], frame_writer=lambda i, frame, res: stamps.append(time.perf_counter())
        )
    times = np.diff(np.asarray([t0] + stamps))
    ress = out.ress
    np.savez(
        args.out,
        frame_seconds=times,
        pose_enc=np.stack([r["camera_pose"][0].numpy() for r in ress]),
        depth=np.stack([r["depth"][0].numpy() for r in ress]),
        world_points=np.stack([r["pts3d_in_other_view"][0].numpy() for r in ress]),
        **({"layer_tokens": np.stack(layers)} if args.dump_layers else {}),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
