"""The `rvggt` commands: what each subcommand does with its parsed arguments
(`rvggt_jax.cli` parses them and dispatches here)."""

import argparse
import dataclasses
import math
from pathlib import Path

from rvggt_jax import output_folder


def _options(args):
    from rvggt_jax.app import UserError
    from rvggt_jax.app.frames import is_live
    from rvggt_jax.arguments import stream_options
    from rvggt_jax.config import DEFAULT_CHUNK, LIVE_CHUNK

    if args.chunk is None:  # files: throughput; a live source: latency
        args.chunk = LIVE_CHUNK if is_live(getattr(args, "input", "") or "") else DEFAULT_CHUNK
    if args.chunk < 1:
        raise UserError(f"--chunk must be >= 1, got {args.chunk}")
    if not 0 <= args.conf < 100:
        raise UserError(f"--conf is a percentile in [0, 100), got {args.conf}")
    if args.max_points < 0:
        raise UserError(f"--max-points must be >= 0, got {args.max_points}")
    if args.loop_gap < 0 or not math.isfinite(args.loop_z):
        raise UserError(f"--loop-gap must be >= 0 and --loop-z a number, got {args.loop_gap} and {args.loop_z}")
    args.intrinsics_values = _known_intrinsics(args)
    if args.intrinsics_values is not None:
        args.points = "depth"
    if not (math.isfinite(args.voxel) and args.voxel >= 0):
        raise UserError(f"--voxel must be a size >= 0 (0 = off), got {args.voxel}")
    if getattr(args, "map_file", None) is not None:  # rvggt localize: the map's own options
        from rvggt_jax.app.state_io import map_options

        return map_options(args.map_file, args.attention)
    # Without --capacity a new stream's is the most that fits the machine (app.resume
    # chooses it at the first frame's size), a resumed or continued one keeps its state's.
    try:
        return stream_options(args, capacity_known=args.capacity is not None)
    except ValueError as e:
        raise UserError(str(e)) from None


def _known_intrinsics(args):
    """The cameras the user gave (--intrinsics or --intrinsics-file), or None."""
    from rvggt_jax.app import UserError, known_cameras

    flag, file = getattr(args, "intrinsics", None), getattr(args, "intrinsics_file", None)
    if flag and file:
        raise UserError("give --intrinsics or --intrinsics-file, not both")
    if flag:
        return known_cameras.from_flag(flag)
    return known_cameras.read_file(file) if file else None


def _settings_record(args) -> dict:
    """The command line as run.json records it (the flags as given, JSON values only)."""
    return {k: v for k, v in vars(args).items() if k not in ("run", "intrinsics_values")}


def _settings(args):
    from rvggt_jax.app.output_options import settings_from

    return settings_from(args, intrinsics=getattr(args, "intrinsics_values", None))


def _load_weights(path, config_path):
    import rvggt_jax
    from rvggt_jax.app import UserError
    from rvggt_jax.config import config_from_file
    from rvggt_jax.porting.convert import ConversionError
    from rvggt_jax.porting.torch_pickle import UnsafeCheckpointError

    try:
        cfg = config_from_file(config_path) if config_path else None
    except ValueError as e:
        raise UserError(str(e)) from None
    from rvggt_jax import reading
    from rvggt_jax.checkpoint import resolve

    reading.check_regular(resolve(path), "weights file")  # missing, a folder, a FIFO: one line
    try:
        return rvggt_jax.load(path, cfg)
    except (ConversionError, UnsafeCheckpointError) as e:
        first = str(e).splitlines()
        message = first[0] if first else type(e).__name__
        message = message if message.startswith(str(path)) else f"{path}: {message}"
        raise UserError(message + (f" (first: {first[1].strip()})" if len(first) > 1 else "")) from None
    except Exception as e:  # noqa: BLE001 - any failure to parse a weights file is the file's problem
        detail = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"cannot load weights {path}: {detail}") from None


def _input_width(args: argparse.Namespace) -> tuple[int | None, int]:
    """--size, or by default the model's native width (`checkpoint.native_width`)."""
    from rvggt_jax.arguments import parse_size
    from rvggt_jax.checkpoint import native_width

    return parse_size(args.size) if args.size is not None else (None, native_width(args.weights))


def _source_of(args: argparse.Namespace, width: int):
    """The input's `frames.FrameSource`: a camera or stream URL, else a file, folder or glob."""
    from rvggt_jax.app import UserError
    from rvggt_jax.app.frames import FileSource, LiveSource, is_live

    if is_live(args.input):
        return LiveSource(args.input, target_width=width, max_frames=args.max_frames, duration=args.duration)
    if args.duration is not None:
        raise UserError("--duration applies to a live source (a camera or a stream URL)")
    return FileSource(
        args.input, every=args.every, fps=args.fps, max_frames=args.max_frames, target_width=width, strict=args.strict
    )


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from rvggt_jax.app import UserError
    from rvggt_jax.app.reconstruct import Run, reconstruct
    from rvggt_jax.arguments import input_paths

    options = _options(args)
    height, width = _input_width(args)
    if height is not None:
        raise UserError(
            "rvggt reconstruct takes the model input width (--size W); the height follows the "
            "input's aspect ratio, as the official preprocessing does"
        )
    source = _source_of(args, width)
    out = Path(args.out)
    output_folder.check_state_file(args.save_state)
    _check_export_names(source, out)
    if args.resume and args.map:
        raise UserError("give --resume (the same input, continued) or --map (another input after a map), not both")
    from rvggt_jax import reading

    for flag, path in (("--resume", args.resume), ("--map", args.map), ("the map", getattr(args, "map_file", None))):
        if path:
            reading.check_regular(path, flag)  # missing, a folder, a FIFO: one line, before the weights load
    cfg, params = _load_weights(args.weights, args.config)
    if width % cfg.patch_size:
        raise UserError(f"--size must be a multiple of {cfg.patch_size}, got {width}")
    inputs = [*input_paths(args), *(source.files or [])]  # each frame by identity
    from rvggt_jax.app.rerun_log import is_viewer_address

    rerun_file = None if is_viewer_address(args.rerun) else args.rerun  # an address is no file of ours
    output_folder.refuse_output_names(out, ("--save-state", args.save_state), ("--rerun", rerun_file))
    # A state continued into its own file (--resume X --save-state X) is read whole at the
    # start and replaced by a rename at the end.
    continued = [args.resume, args.map]
    with output_folder.owning(
        out, inputs, [args.save_state, rerun_file], source=args.input, replaceable=continued
    ) as folder:
        previous = output_folder.prepare(out, args.overwrite, folder)
        scene = _start_view(args) if args.view else None
        try:
            run = Run(
                source,
                cfg,
                params,
                out,
                options,
                args.capacity,
                _settings(args),
                save_state_to=args.save_state or None,
                resume_from=args.resume or None,
                settings_record=_settings_record(args),
                view=scene,
                rerun_to=Path(rerun_file) if rerun_file else (args.rerun or None),
                previous=tuple(previous),
                map_from=args.map or None,
                localize_map=getattr(args, "map_file", None) or None,
            )
            record = reconstruct(run)
            seconds = record["timings"]["total_s"]
            print(
                f"wrote {out}: {record['frames']} frames, {record['points']} points in {seconds:.1f} s"
                + ("" if args.view else f"; next: rvggt view {out}"),
                flush=True,
            )
            if scene is not None:
                from rvggt_jax.app.viewer import load_loops

                scene.show_loops(load_loops(out, [f.number for f in scene.frames]))  # known once the run is done
                _serve_until_interrupt(scene, f"the viewer stays up at {scene.url}; Ctrl-C to close it")
        finally:
            if scene is not None:
                scene.close()
    return _exit_code(record)


def _check_export_names(source, out: Path) -> None:
    """Each frame's export name fits the filesystem (an image list's names, a video's
    stem with the frame number): before any compute."""
    from rvggt_jax.app.exports import colmap_image_name

    if source.files is not None:
        output_folder.check_export_names(out, {str(f): colmap_image_name(f.name) for f in source.files})
    elif source.kind == "video":
        name = f"{source.video.stem}_{0:06d}"
        output_folder.check_export_names(out, {name: colmap_image_name(name)})


def cmd_localize(args: argparse.Namespace) -> int:
    """`rvggt localize MAP INPUT`: `rvggt reconstruct INPUT` against the saved map, which
    it only reads (no state is saved; the map's options)."""
    return cmd_reconstruct(args)


def _exit_code(record: dict) -> int:
    """0, or 128 + the signal that interrupted the run (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP)."""
    import signal

    if not record["interrupted"]:
        return 0
    return 128 + int(getattr(signal, record.get("signal") or "SIGINT", signal.SIGINT))


def _start_view(args):
    from rvggt_jax.app import UserError

    try:
        from rvggt_jax.app.viewer import Scene
    except ImportError:
        raise UserError("--view needs viser: pip install 'rvggt-jax[view]'") from None
    scene = Scene([], host=args.view_host, port=args.view_port)
    print(f"viewer: {scene.url} (frames appear as they finish)", flush=True)
    return scene


def _serve_until_interrupt(scene, message: str) -> None:
    import time

    print(message, flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass


def _synthetic_verdict() -> str:
    """What the shipped model's card measured of it (synthetic_metrics.json's diagnosis)."""
    import json

    from rvggt_jax.checkpoint import resolve
    from rvggt_jax.training.validate import reads_its_input

    try:
        d = json.loads(resolve("synthetic").with_name("synthetic_metrics.json").read_text())["diagnosis"]
        reads = reads_its_input(d)
    except (OSError, ValueError, KeyError, TypeError):  # a damaged install: the banner never stops the demo
        return "What it has learned: rvggt_jax/weights/MODEL_CARD.md."
    if reads:
        what = f"It reads its input: depth AbsRel {d['depth_abs_rel']:.3f} against {d['mean_map_abs_rel']:.3f}"
        return what + " for one map drawn for every frame (rvggt_jax/weights/MODEL_CARD.md)."
    return (
        "This model does not read its input: it draws the average room of its training data\n"
        "(rvggt_jax/weights/MODEL_CARD.md; python -m experiments.diagnose_model)."
    )


def cmd_demo(args: argparse.Namespace) -> int:
    import time

    import jax

    from rvggt_jax.app.frames import ArraySource
    from rvggt_jax.app.reconstruct import Run, reconstruct
    from rvggt_jax.demo import demo_sequence

    if args.frames < 1:
        from rvggt_jax.app import UserError

        raise UserError("--frames must be >= 1")
    print(
        "rvggt demo: a procedural room rendered here, reconstructed by the small model trained here on such\n"
        "rooms (--weights synthetic; not the official StreamVGGT model, which is for real images).\n"
        + _synthetic_verdict()
    )
    out = Path(args.out)
    with output_folder.owning(out, inputs=[]) as folder:
        previous = output_folder.prepare(out, args.overwrite, folder)
        t0 = time.perf_counter()
        print("rendering the room and loading the synthetic model ...", flush=True)
        frames = demo_sequence(args.frames)
        cfg, params = _load_weights("synthetic", None)
        print(
            f"  {time.perf_counter() - t0:.1f} s; streaming {args.frames} frames (the first chunk compiles) ...",
            flush=True,
        )
        args.policy, args.top_k, args.anchor, args.threshold = "segment", 15, 1, "mean+0.3std"
        args.capacity, args.bounded, args.pose_aware, args.pose_reading, args.dtype = (
            max(args.frames, 16),  # room for every frame, and at least the budget 1 + 15
            True,
            "off",
            "reference",
            "float32",
        )
        args.resume = None
        options = _options(args)
        run = Run(
            ArraySource(frames, "demo"),
            cfg,
            params,
            out,
            options,
            args.capacity,
            _settings(args),
            settings_record={"demo": True, "frames": args.frames},
            previous=tuple(previous),
        )
        record = reconstruct(run)
        print(
            f"wrote {out}: {record['frames']} frames, {record['points']} points "
            f"({time.perf_counter() - t0:.1f} s in all on {jax.local_devices()[0]}, of which "
            f"{record['timings']['total_s']:.1f} s streaming and export)"
        )
    print(f"next: rvggt view {out}")
    return 0


def _outside_out(inputs: list[str], out_root: Path) -> tuple[list[str], list[str]]:
    """The inputs outside --out, and those dropped: a re-run's shell glob (`*/`) finds an
    earlier batch's --out (it holds batch.json) among the inputs."""
    import os
    import sys

    from rvggt_jax.app import UserError
    from rvggt_jax.app.batch import BATCH_FILES

    real_out = Path(os.path.realpath(out_root))
    kept, dropped = list(inputs), []
    if any((out_root / name).exists() for name in BATCH_FILES):  # an earlier batch's --out
        for spec in inputs:
            real = Path(os.path.realpath(spec))
            if real == real_out or real_out in real.parents:
                print(f"note: {spec} is this batch's --out {out_root} (or in it): not an input", file=sys.stderr)
                kept.remove(spec)
                dropped.append(spec)
    if not kept:
        raise UserError("no inputs outside --out")
    return kept, dropped


@dataclasses.dataclass(frozen=True)
class _BatchJob:
    """What every input of a batch shares: its flags, the model, the stream's options
    and export settings, the model input width, the files the command names (never
    written over) and --out."""

    args: argparse.Namespace
    cfg: object
    params: dict
    options: object
    settings: object
    width: int
    named: list
    out_root: Path

    def reconstruct(self, spec: str, out_dir: Path) -> dict:
        """One input of the batch into its own folder `out_dir` inside --out."""
        import os

        from rvggt_jax.app import UserError
        from rvggt_jax.app.batch import BATCH_FILES
        from rvggt_jax.app.frames import FileSource
        from rvggt_jax.app.reconstruct import Run, reconstruct

        a = self.args
        source = FileSource(
            spec, every=a.every, fps=a.fps, max_frames=a.max_frames, target_width=self.width, strict=a.strict
        )
        record = {**_settings_record(a), "input": spec}  # which of the inputs (a re-run finds it by this)
        if Path(os.path.realpath(out_dir)).parent != Path(os.path.realpath(self.out_root)):  # "dir/.." and the like
            raise UserError(f"input {spec!r} would get the output folder {out_dir}, not one inside --out")
        if out_dir.name in BATCH_FILES:
            raise UserError(f"input {spec!r} would get the output folder {out_dir}, a name the batch writes; rename it")
        frames = source.files or []  # each frame by identity
        with output_folder.owning(out_dir, [*self.named, *frames], source=spec) as folder:
            previous = output_folder.prepare(out_dir, True, folder)  # our own files of an unfinished earlier try go
            run = Run(
                source,
                self.cfg,
                self.params,
                out_dir,
                self.options,
                a.capacity,
                self.settings,
                settings_record=record,
                log=lambda m: None,
                previous=tuple(previous),
            )
            return reconstruct(run)


def cmd_batch(args: argparse.Namespace) -> int:
    from rvggt_jax import processes
    from rvggt_jax.app import UserError
    from rvggt_jax.app.batch import list_inputs, merge, run_share
    from rvggt_jax.arguments import input_paths
    from rvggt_jax.files import guarded_by

    if args.save_state or args.resume or args.map:
        raise UserError("rvggt batch does not take --save-state/--resume/--map (a re-run skips the finished inputs)")
    process, count = processes.join(args)  # before anything touches a JAX backend
    inputs = list_inputs(args.inputs)
    options = _options(args)
    height, width = _input_width(args)
    if height is not None:
        raise UserError("rvggt batch takes the model input width (--size W)")
    out_root = Path(args.out)
    inputs, dropped = _outside_out(inputs, out_root)
    named = [p for p in input_paths(args) if p not in dropped]
    root_folder = output_folder.OutputFolder(out_root, inputs=[*inputs, *named])  # batch.json, the statuses
    root_folder.check_root()  # before anything is made: not in an input folder, holding none
    cfg, params = _load_weights(args.weights, args.config)  # once per process, before --out is made
    settings = _settings(args)
    # A shared lock on --out: the batch's processes share it; a `rvggt reconstruct` running
    # there (an exclusive lock) refuses the batch, and the batch refuses it.
    root_folder.lock(shared=True)
    # The batch's own records, which every run of it rewrites.
    root_folder.allow_replacing(
        [out_root / "batch.json", *(out_root / ".batch" / f"process-{i}.json" for i in range(count))]
    )
    job = _BatchJob(args, cfg, params, options, settings, width, named, out_root)
    try:
        with guarded_by(root_folder.check):
            statuses = run_share(inputs, out_root, process, count, job.reconstruct)
        processes.barrier("rvggt-batch-shares-finished")
        failed = any(s["status"] == "failed" for s in statuses)
        if process == 0:
            with guarded_by(root_folder.check):
                summary = merge(out_root, inputs, count)
            print(
                f"wrote {out_root / 'batch.json'}: {summary['done']} done, {summary['skipped']} skipped, "
                f"{summary['failed']} failed of {len(inputs)} inputs over {count} process(es)",
                flush=True,
            )
            failed = bool(summary["failed"])
        processes.leave()  # together, after batch.json, before either process exits
    finally:
        root_folder.unlock()
    return 1 if failed else 0


def cmd_view(args: argparse.Namespace) -> int:

    from rvggt_jax.app import UserError

    try:
        import viser  # noqa: F401
    except ImportError:
        raise UserError("rvggt view needs viser: pip install 'rvggt-jax[view]'") from None
    from rvggt_jax.app.viewer import serve

    if args.max_points < 1:
        raise UserError(f"--max-points must be >= 1, got {args.max_points}")
    if not Path(args.out_dir).is_dir():
        raise UserError(f"{args.out_dir} is not a folder")
    scene = serve(Path(args.out_dir), args.host, args.port, args.max_points)
    try:
        _serve_until_interrupt(scene, f"viewer: {scene.url}  ({len(scene.frames)} frames; Ctrl-C to stop)")
    finally:
        scene.close()
    return 0


def cmd_build_kernels(args: argparse.Namespace) -> int:
    """Builds (or finds cached) the cpu-flash kernel for each target and says where it is;
    with --measure, times the CPU backends for that model's shapes and caches the choice."""
    from rvggt_jax.app import UserError
    from rvggt_jax.kernels import cpu_flash

    for march in args.march or [cpu_flash.default_march()]:
        try:
            build = cpu_flash.prepare(march)
        except cpu_flash.BuildError as e:
            raise UserError(str(e)) from None
        print(f"cpu-flash -march={march}: {build.isa} kernel at {build.path}")
    if args.measure:
        from rvggt_jax.arguments import as_flag, exact_size
        from rvggt_jax.config import RetrievalConfig, StreamOptions
        from rvggt_jax.presets import PRESETS, default_size
        from rvggt_jax.stream import choose_attention

        if args.measure not in PRESETS:
            raise UserError(f"--measure must be one of {', '.join(PRESETS)}, got {args.measure!r}")
        try:
            retrieval = RetrievalConfig(top_k=args.top_k)
        except ValueError as e:
            raise UserError(as_flag(str(e))) from None
        cfg = PRESETS[args.measure][0]
        hw = default_size(args.measure) if args.size is None else exact_size(args.size)
        options = StreamOptions(dtype=args.dtype, retrieval=retrieval)
        choice = choose_attention(options, cfg, hw, options.retrieval.budget)
        print(f"auto at {hw[1]}x{hw[0]}, {choice.shape.history} history frames: {choice.backend} ({choice.describe()})")
    return 0
