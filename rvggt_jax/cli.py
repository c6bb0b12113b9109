"""The `rvggt` command: reconstruct, convert, demo."""

import argparse
import shutil
import sys
from pathlib import Path

KNOWN_OUTPUTS = (
    "points.ply",
    "scene.glb",
    "cameras.json",
    "trajectory.txt",
    "retrieval.json",
    "run.json",
    "preview.png",
)
KNOWN_FOLDERS = ("colmap", "depth")


def _add_output_options(p):
    g = p.add_argument_group("outputs")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--overwrite", action="store_true", help="write into an existing output folder")
    g.add_argument("--chunk", type=int, default=8, help="frames per compiled scan call (default 8)")
    g.add_argument(
        "--conf",
        type=float,
        default=50.0,
        help="per frame, keep the points above this confidence percentile (default 50; 0 keeps all)",
    )
    g.add_argument("--voxel", type=float, default=0.0, help="voxel size for point downsampling (default off)")
    g.add_argument(
        "--max-points",
        type=int,
        default=5_000_000,
        help="cap of the exported point cloud: a random subset of the kept points (default 5,000,000; "
        "0 = no cap, host memory then grows with the video)",
    )
    g.add_argument("--no-depth", action="store_true", help="do not write depth/")
    g.add_argument("--save-state", default=None, help="write the stream state here at the end")
    g.add_argument("--resume", default=None, help="continue from a state saved with --save-state")


def _options(args):
    from rvggt_jax.app import UserError
    from rvggt_jax.arguments import stream_options

    if args.chunk < 1:
        raise UserError(f"--chunk must be >= 1, got {args.chunk}")
    if not 0 <= args.conf < 100:
        raise UserError(f"--conf is a percentile in [0, 100), got {args.conf}")
    if args.max_points < 0:
        raise UserError(f"--max-points must be >= 0, got {args.max_points}")
    given = args.capacity
    if given is None and not args.resume:
        args.capacity = 128  # the default of a new stream (a resumed one keeps its state's)
    try:
        return stream_options(args, capacity_known=args.capacity is not None)
    except ValueError as e:
        raise UserError(str(e)) from None
    finally:
        args.capacity = given


def _prepare_out(out: Path, overwrite: bool):
    from rvggt_jax.app import UserError

    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"output folder {out} exists and is not empty (pass --overwrite)")
        for name in KNOWN_OUTPUTS:
            (out / name).unlink(missing_ok=True)
        for name in KNOWN_FOLDERS:
            shutil.rmtree(out / name, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)


def _settings(args):
    from rvggt_jax.app.reconstruct import OutputSettings

    return OutputSettings(
        chunk=args.chunk,
        conf_percentile=args.conf,
        voxel=args.voxel,
        depth_maps=not args.no_depth,
        max_points=args.max_points,
    )


def _load_weights(path, config_path):
    import rvggt_jax
    from rvggt_jax.app import UserError
    from weights_convert.convert import ConversionError
    from weights_convert.torch_pickle import UnsafeCheckpointError

    try:
        cfg = rvggt_jax.ModelConfig.from_json(config_path) if config_path else None
        return rvggt_jax.load(path, cfg)
    except FileNotFoundError:
        raise UserError(f"weights file {path} does not exist") from None
    except (ConversionError, UnsafeCheckpointError) as e:
        first = str(e).splitlines()
        raise UserError(f"{path}: " + first[0] + (f" (first: {first[1].strip()})" if len(first) > 1 else "")) from None
    except (ValueError, OSError) as e:
        raise UserError(f"cannot load weights {path}: {e}") from None


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from rvggt_jax.app import UserError
    from rvggt_jax.app.frames import FrameSource
    from rvggt_jax.app.reconstruct import reconstruct
    from rvggt_jax.arguments import parse_size

    options = _options(args)
    height, width = parse_size(args.size)
    if height is not None:
        raise UserError(
            "rvggt reconstruct takes the model input width (--size W); the height follows the "
            "input's aspect ratio, as the official preprocessing does"
        )
    source = FrameSource(args.input, every=args.every, fps=args.fps, max_frames=args.max_frames, target_width=width)
    out = Path(args.out)
    _prepare_out(out, args.overwrite)
    cfg, params = _load_weights(args.weights, args.config)
    if width % cfg.patch_size:
        raise UserError(f"--size must be a multiple of {cfg.patch_size}, got {width}")
    record = reconstruct(
        source,
        cfg,
        params,
        out,
        options,
        args.capacity,
        _settings(args),
        save_state_to=Path(args.save_state) if args.save_state else None,
        resume_from=Path(args.resume) if args.resume else None,
        settings_record={k: v for k, v in vars(args).items() if k != "run"},
    )
    print(f"wrote {out}: {record['frames']} frames, {record['points']} points")
    return 130 if record["interrupted"] else 0


def cmd_demo(args: argparse.Namespace) -> int:
    import jax

    from rvggt_jax.app.frames import ArraySource
    from rvggt_jax.app.reconstruct import reconstruct
    from rvggt_jax.demo import synthetic_sequence
    from rvggt_jax.testing import small_model

    if args.frames < 1:
        from rvggt_jax.app import UserError

        raise UserError("--frames must be >= 1")
    print(
        "rvggt demo: a procedurally rendered sequence through a tiny RANDOM model.\n"
        "Random weights give no meaningful geometry; this shows the whole pipeline and its outputs."
    )
    out = Path(args.out)
    _prepare_out(out, args.overwrite)
    cfg, params = small_model()
    args.policy, args.top_k, args.anchor, args.threshold = "segment", 4, 1, "mean+0.3std"
    args.capacity, args.bounded, args.pose_aware, args.pose_reading, args.dtype = 8, True, "off", "reference", "float32"
    args.resume = None
    options = _options(args)
    record = reconstruct(
        ArraySource(synthetic_sequence(args.frames), "demo"),
        cfg,
        params,
        out,
        options,
        args.capacity,
        _settings(args),
        settings_record={"demo": True, "frames": args.frames},
    )
    print(
        f"wrote {out}: {record['frames']} frames, {record['points']} points "
        f"({record['timings']['total_s']:.1f} s on {jax.devices()[0]})"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    from rvggt_jax.arguments import add_size_argument, add_stream_arguments, deprecated_alias

    ap = argparse.ArgumentParser(prog="rvggt", description="Streaming 3D reconstruction (RetrieveVGGT in JAX)")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reconstruct", help="reconstruct a video, an image folder or a glob")
    r.add_argument("input", help="video file (anything OpenCV opens), image folder, or glob pattern")
    r.add_argument("--weights", required=True, help="converted .safetensors, or the official .pth/.safetensors")
    r.add_argument("--config", default=None, help="model config JSON (only for non-standard checkpoints)")
    r.add_argument("--every", type=int, default=1, help="keep every k-th frame")
    r.add_argument("--fps", type=float, default=None, help="sample a video at about this rate")
    r.add_argument("--max-frames", type=int, default=None)
    add_size_argument(
        r,
        "518",
        "model input width W (official preprocessing: 518; the height follows the "
        "aspect ratio, rounded to a multiple of 14 and cropped to at most 518)",
    )
    deprecated_alias(r, "--width", str)
    add_stream_arguments(
        r,
        capacity=None,
        capacity_help="history slots kept on the device (default 128; about "
        "102 MB each at 518x392 in bf16; a resumed run keeps its state's)",
    )
    _add_output_options(r)
    r.set_defaults(run=cmd_reconstruct)
    d = sub.add_parser("demo", help="the whole pipeline on a built-in synthetic sequence, tiny random model")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--overwrite", action="store_true")
    d.add_argument("--frames", type=int, default=12)
    d.set_defaults(run=cmd_demo, chunk=4, conf=50.0, voxel=0.0, no_depth=False, max_points=5_000_000)
    c = sub.add_parser("convert", help="convert the official checkpoint (same as python -m weights_convert)")
    c.add_argument("rest", nargs=argparse.REMAINDER)
    c.set_defaults(run=None)
    args = ap.parse_args(argv)
    if args.command == "convert":
        from weights_convert.__main__ import main as convert_main

        return convert_main(args.rest)
    from rvggt_jax.app import UserError

    try:
        return args.run(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
