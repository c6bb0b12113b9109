"""Runs the official PyTorch StreamVGGT/RetrieveVGGT code for the side-by-side benchmark.

Invoked by `experiments/bench_speed.py` in its own process (any Python with torch), with
the path of a checkout of the official RetrieveVGGT repository that the user provides;
nothing of it is vendored. Modes:

  init: build the official model at our config with seeded random weights and save its
        state dict as .safetensors (official key names), so both sides share weights;
  checkpoint: the official full-size class `StreamVGGT()` (track head included) with
        seeded random weights, saved by `torch.save` as the official `.pth` is
        (--config is not read; the benchmark of the full model through the tool uses it);
  run:  stream the frames through the official `inference()` (optionally with
        query-driven retrieval) and save per-frame wall times and outputs;
  steady: per-frame seconds with --history frames already in the caches (without --config:
        the full-size model with seeded random weights; --weights is then not read);
  modules: the official modules one at a time (DINOv2, a frame block, a global block
        over cached frames, the camera head with an empty cache and then with the first
        frame's, both DPT heads) on seeded inputs, with the weights given, saved as one .npz: the
        per-module parity fixture `tests/data/official_modules.npz`.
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


def dump_modules(model, seed: int, out: str) -> None:
    """Every module's inputs and outputs (float32, batch axis dropped) into `out` (.npz).
    Inputs are drawn with std 1, like the tokens the network carries, from `seed`."""
    import torch

    agg = model.aggregator
    gen = torch.Generator().manual_seed(seed)
    draw = lambda *shape: torch.randn(*shape, generator=gen)  # noqa: E731
    h, w = 4, 5
    ps, ns, c = agg.patch_size, agg.patch_start_idx, agg.camera_token.shape[-1]
    p_total, heads = ns + h * w, agg.global_blocks[0].attn.num_heads
    image = torch.rand(1, 3, h * ps, w * ps, generator=gen)
    pos = agg.position_getter(1, h, w, device=image.device) + 1
    pos = torch.cat([torch.zeros(1, ns, 2, dtype=pos.dtype), pos], dim=1)
    tokens = draw(1, p_total, c)
    past_k, past_v = draw(2, 1, heads, 3, p_total, c // heads).unbind(0)  # 3 cached frames, raw
    layer_tokens = draw(len(agg.global_blocks), 1, 1, p_total, 2 * c)  # [L, B, S, P, 2C]
    second = draw(len(agg.global_blocks), 1, 1, p_total, 2 * c)  # a second frame's
    with torch.no_grad():
        normed = ((image[None] - agg._resnet_mean) / agg._resnet_std)[0]  # the mean is [1, 1, 3, 1, 1]
        dino = agg.patch_embed(normed)["x_norm_patchtokens"]
        frame_block = agg.frame_blocks[0](tokens, pos=pos)
        global_block, _ = agg.global_blocks[1](tokens, pos=pos, past_key_values=(past_k, past_v), use_cache=True)
        # The streaming path (use_cache), the one inference runs: a frame's iterations attend
        # to its earlier iterations and to every iteration of the cached frames.
        empty = [None] * len(model.camera_head.trunk)
        first, cache = model.camera_head(list(layer_tokens), past_key_values_camera=empty, use_cache=True)
        cached, _ = model.camera_head(list(second), past_key_values_camera=cache, use_cache=True)
        depth, depth_conf = model.depth_head(list(layer_tokens), image[None], ns)
        points, points_conf = model.point_head(list(layer_tokens), image[None], ns)
    arrays = dict(
        image=image[0].permute(1, 2, 0),  # [H, W, 3]
        tokens=tokens[0],  # [P, C]
        past_k=past_k[0],  # [H, 3, P, Dh] before k-norm and RoPE, as the official cache holds them
        past_v=past_v[0],
        layer_tokens=layer_tokens[:, 0, 0],  # [L, P, 2C]
        second_layer_tokens=second[:, 0, 0],
        dino_patch_tokens=dino[0],  # [h*w, C]
        frame_block=frame_block[0],  # [P, C]
        global_block=global_block[0],  # [P, C]: global block 1 over the tokens and 3 cached frames
        camera_poses=torch.stack(first)[:, 0, 0],  # [4, 9] each iteration's, the first frame (empty cache)
        camera_poses_cached=torch.stack(cached)[:, 0, 0],  # [4, 9] the second frame's, with the first's cache
        depth=depth[0, 0],  # [H, W, 1]
        depth_conf=depth_conf[0, 0],  # [H, W]
        world_points=points[0, 0],  # [H, W, 3]
        world_points_conf=points_conf[0, 0],
    )
    np.savez_compressed(out, **{k: v.numpy().astype(np.float32) for k, v in arrays.items()})


def time_parts(model) -> dict:
    """Seconds spent in each part's modules ({part: [seconds]}, the parts of our
    `experiments.profile_step`), summed over the run, from forward pre- and post-hooks
    (the CPU path is synchronous). The rest of a frame (retrieval's scoring and gathers,
    the KV cache's concatenations, preprocessing) is what the frame's wall time leaves."""
    agg = model.aggregator
    parts = {
        "dino": [agg.patch_embed],
        "frame_blocks": list(agg.frame_blocks),
        "global_blocks": list(agg.global_blocks),
        "camera_head": [model.camera_head],
        "depth_head": [model.depth_head],
        "point_head": [model.point_head],
    }
    spent = {part: [0.0] for part in parts}
    for part, modules in parts.items():
        for module in modules:

            def pre(module, inputs):
                module._started = time.perf_counter()

            def post(module, inputs, output, total=spent[part]):
                total[0] += time.perf_counter() - module._started

            module.register_forward_pre_hook(pre)
            module.register_forward_hook(post)
    return spent


def stream_frames(model, frames, caches=None, on_frame=None, first_index: int = 0, keep: int | None = None):
    """The official `inference()` loop's per-frame work (aggregator with its KV cache, the
    camera head with its own, both DPT heads), from `caches` = (aggregator, camera) lists
    if given; returns the caches after the last frame. With `keep`, the caches are cut back
    to their last `keep` frames after each frame (the camera's: 4 iterations a frame), so
    every frame attends the same number."""
    import torch

    agg_cache, cam_cache = caches or ([None] * model.aggregator.depth, [None] * model.camera_head.trunk_depth)
    with torch.no_grad():
        for i, frame in enumerate(frames):
            images = frame[None, None]
            tokens, start, agg_cache = model.aggregator(
                images, past_key_values=agg_cache, use_cache=True, past_frame_idx=first_index + i
            )
            _, cam_cache = model.camera_head(tokens, past_key_values_camera=cam_cache, use_cache=True)
            model.depth_head(tokens, images=images, patch_start_idx=start)
            model.point_head(tokens, images=images, patch_start_idx=start)
            if keep is not None:  # [B, H, frames, N, Dh]; the camera's [B, H, 4 x frames, 1, Dh]
                # In place: the caller's lists are these, so no older cache stays referenced.
                agg_cache[:] = [(k[:, :, -keep:], v[:, :, -keep:]) for k, v in agg_cache]
                cam_cache[:] = [(k[:, :, -4 * keep :], v[:, :, -4 * keep :]) for k, v in cam_cache]
            if on_frame is not None:
                on_frame(i)
    return agg_cache, cam_cache


def steady(model, history: int, frames, out: str) -> None:
    """Per-frame seconds with `history` frames cached (the official StreamVGGT path: every
    cached frame attended; the caches cut back to `history` frames after each frame). The
    caches of one real frame are repeated along their frame axis to `history` frames:
    shapes are what `history` streamed frames leave, without streaming them. Saves
    frame_seconds, the caches' bytes and the peak RSS."""
    import resource

    agg_cache, cam_cache = stream_frames(model, frames[:1])
    agg_cache = [(k.repeat(1, 1, history, 1, 1), v.repeat(1, 1, history, 1, 1)) for k, v in agg_cache]
    cam_cache = [(k.repeat(1, 1, history, 1, 1), v.repeat(1, 1, history, 1, 1)) for k, v in cam_cache]
    cache_bytes = sum(t.numel() * t.element_size() for pair in agg_cache + cam_cache for t in pair)
    stamps = [time.perf_counter()]
    stamp = lambda i: stamps.append(time.perf_counter())  # noqa: E731
    stream_frames(model, frames[1:], (agg_cache, cam_cache), stamp, first_index=history, keep=history)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    np.savez(out, frame_seconds=np.diff(stamps), cache_bytes=cache_bytes, peak_rss_mib=peak, history=history)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("init", "checkpoint", "run", "modules", "steady"))
    ap.add_argument("--checkout", required=True)
    ap.add_argument("--config", default=None, help="our model config JSON (init, run)")
    ap.add_argument("--weights", help="safetensors of the official keys (all modes but steady without --config)")
    ap.add_argument("--frames", help="npz with frames [T, 3, H, W] (run)")
    ap.add_argument("--out", help="npz of outputs and per-frame times (run), or of modules (modules)")
    ap.add_argument("--policy", default="segment", choices=("segment", "topk", "full"))
    ap.add_argument("--top-k", type=int, default=47)
    ap.add_argument("--anchor", type=int, default=1)
    ap.add_argument("--threshold", default="mean+0.3std")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--history", type=int, default=48, help="steady: frames already cached")
    ap.add_argument("--profile", action="store_true", help="run: also save each part's seconds (part_seconds_*)")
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

        if args.weights is None:
            ap.error("checkpoint needs --weights (the .pth to write)")
        torch.save(StreamVGGT().state_dict(), args.weights)
        return 0
    if args.mode == "steady" and args.config is None:  # the full-size model, seeded random weights
        from streamvggt.models.streamvggt import StreamVGGT

        model = StreamVGGT().eval()
        model.track_head = None
        steady(model, args.history, torch.from_numpy(np.load(args.frames)["frames"]), args.out)
        return 0
    if args.config is None or args.weights is None:
        ap.error(f"{args.mode} needs --config and --weights")
    cfg = json.loads(Path(args.config).read_text())
    model = build_model(cfg)
    if args.mode == "init":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, args.weights)
        return 0
    from safetensors.torch import load_file

    model.load_state_dict(load_file(args.weights), strict=True)
    if args.mode == "modules":
        dump_modules(model, args.seed, args.out)
        return 0
    if args.mode == "steady":
        steady(model, args.history, torch.from_numpy(np.load(args.frames)["frames"]), args.out)
        return 0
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
    spent = time_parts(model) if args.profile else {}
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
        **{f"part_seconds_{k}": np.float64(v[0]) for k, v in spent.items()},
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
