"""`rvggt train`: the command line of a training run (`rvggt_jax.training.run`)."""

import argparse
import sys

from rvggt_jax.config import DEFAULT_MAX_TURN
from rvggt_jax.errors import UserError
from rvggt_jax.training.losses import LOSS_WEIGHTS


def add_train_parser(sub) -> None:
    from rvggt_jax import processes
    from rvggt_jax.arguments import add_size_argument

    t = sub.add_parser(
        "train",
        help="train or fine-tune a model on procedural rooms (or your own sequences) with exact ground truth",
        description="Trains with the causal clip form, VGGT's ground-truth losses and AdamW (warm-up + cosine, "
        "clipping), data parallel over every device; OUT holds checkpoint.npz (resumed when the command runs "
        "again in OUT), log.jsonl, loss.png and model.safetensors (--weights OUT/model.safetensors).",
    )
    t.add_argument("--out", required=True, help="the run's folder (created; resumed if it holds a checkpoint)")
    t.add_argument("--config", default="synthetic", help="a preset (synthetic, small, tiny, mid, full) or config JSON")
    t.add_argument(
        "--weights", default=None, help="start from these weights (fine-tuning); default: training.init's fresh init"
    )
    add_size_argument(t, None, "training frame size HxW (default: the preset's; the synthetic model's 84x112)")
    t.add_argument("--steps", type=int, default=4000, help="optimiser steps of the whole run (default 4000)")
    t.add_argument("--until", type=int, default=None, help="stop at this step (checkpointed; run again to go on)")
    t.add_argument("--batch", type=int, default=2, help="clips per step over all devices (default 2)")
    t.add_argument("--frames", type=int, default=8, help="frames per clip (default 8)")
    t.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (default 5e-4)")
    t.add_argument("--warmup", type=float, default=0.05, help="warm-up fraction of the steps (default 0.05)")
    t.add_argument("--weight-decay", type=float, default=0.05, help="AdamW weight decay (default 0.05)")
    t.add_argument("--clip-norm", type=float, default=1.0, help="gradient clipping norm (default 1.0)")
    t.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="matmul dtype")
    t.add_argument("--remat", action="store_true", help="recompute layers in the backward pass (less memory)")
    t.add_argument("--camera-huber", type=float, default=None, help="Huber width of the camera loss (default L1)")
    default_weights = ",".join(f"{w:g}" for w in LOSS_WEIGHTS)
    t.add_argument(
        "--loss-weights",
        default=default_weights,
        help=f"the camera, depth and point losses' weights, CAMERA,DEPTH,POINTS (default {default_weights}: VGGT's)",
    )
    t.add_argument("--freeze", action="append", default=[], help="freeze parameters matching this glob (repeatable)")
    t.add_argument(
        "--max-stride", type=int, default=4, help="a clip takes every 1st to n-th frame of its walk (default 4)"
    )
    t.add_argument(
        "--max-turn",
        type=float,
        default=DEFAULT_MAX_TURN,
        help=f"no clip frame is turned more than this many degrees from its first (default {DEFAULT_MAX_TURN:g})",
    )
    t.add_argument(
        "--revisits",
        type=float,
        default=0.0,
        help="the share of clips cut as retrieval feeds a frame: frames from anywhere earlier in the "
        "walk that see what the first sees, not neighbours (default 0)",
    )
    t.add_argument("--seed", type=int, default=0, help="initialisation and data seed (default 0)")
    t.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints (default 200)")
    t.add_argument("--log-every", type=int, default=10, help="steps between log lines (default 10)")
    t.add_argument("--export-dtype", choices=("float32", "float16"), default="float32", help="model.safetensors dtype")
    processes.add_process_arguments(t)
    t.set_defaults(run=cmd_train)


def _loss_weights(text: str) -> tuple[float, float, float]:
    """'C,D,P' -> three finite weights >= 0, not all 0."""
    try:
        weights = tuple(float(part) for part in text.split(","))
    except ValueError:
        weights = ()
    if len(weights) != 3 or not all(0 <= w < float("inf") for w in weights) or not any(weights):
        raise UserError(f"--loss-weights must be CAMERA,DEPTH,POINTS: three numbers >= 0, not all 0; got {text!r}")
    return weights


def cmd_train(args: argparse.Namespace) -> int:
    from rvggt_jax import processes

    processes.join(args)
    import jax

    from rvggt_jax.arguments import exact_size
    from rvggt_jax.data.clips import ClipCut, SceneDataset
    from rvggt_jax.presets import PRESETS, resolve_config
    from rvggt_jax.training.init import training_params
    from rvggt_jax.training.run import RunPlan, train
    from rvggt_jax.training.trainer import TrainConfig

    for flag in ("steps", "batch", "frames", "checkpoint_every", "log_every", "max_stride"):
        if getattr(args, flag) < 1:
            raise UserError(f"--{flag.replace('_', '-')} must be at least 1")
    loss_weights = _loss_weights(args.loss_weights)
    if args.frames < 2:
        raise UserError("--frames must be at least 2 (a clip's cameras are relative to its first)")
    try:
        cfg = resolve_config(args.config)
    except ValueError as e:
        raise UserError(str(e)) from None
    size = exact_size(args.size) if args.size else PRESETS.get(args.config, PRESETS["synthetic"])[1]
    try:
        cfg.check_image_size(*size)
    except ValueError as e:
        raise UserError(f"--size: {e}") from None
    if args.weights:
        from rvggt_jax.app.commands import _load_weights

        cfg, params = _load_weights(args.weights, None)
    else:
        params = training_params(cfg, jax.random.key(args.seed))
    tc = TrainConfig(
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        warmup=args.warmup,
        weight_decay=args.weight_decay,
        clip_norm=args.clip_norm,
        dtype=args.dtype,
        remat=args.remat,
        camera_delta=args.camera_huber,
        loss_weights=loss_weights,
        freeze=tuple(args.freeze),
        seed=args.seed,
    )
    if not 0 < args.max_turn <= 180:
        raise UserError("--max-turn must be in (0, 180] degrees")
    if not 0 <= args.revisits <= 1:
        raise UserError("--revisits must be a share in [0, 1]")
    cut = ClipCut(max_stride=args.max_stride, max_turn=args.max_turn, revisits=args.revisits)
    dataset = SceneDataset(args.seed, args.frames, size, cut=cut)
    data_meta = {
        "kind": "procedural rooms",
        "seed": args.seed,
        "frames": args.frames,
        "size": list(size),
        "max_stride": args.max_stride,
        "max_turn": args.max_turn,
        "interleave": dataset.interleave,
        "revisits": args.revisits,
    }
    try:
        result = train(
            args.out,
            cfg,
            tc,
            dataset,
            params,
            data_meta,
            RunPlan(args.until, args.checkpoint_every, args.log_every, export_dtype=args.export_dtype),
        )
    except ValueError as e:
        raise UserError(str(e)) from None
    if result.signum is not None:
        print(f"stopped at step {int(result.state.step)}; run the same command to resume", file=sys.stderr)
        return 128 + result.signum
    return 0
