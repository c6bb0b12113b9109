"""The `rvggt` command line: the parser of every subcommand and the dispatch (one
error line and an exit code for every way a command fails); the commands themselves are
`rvggt_jax.app.commands`."""

import argparse
import os
import sys
import warnings

from rvggt_jax.app.commands import cmd_batch, cmd_build_kernels, cmd_demo, cmd_localize, cmd_reconstruct, cmd_view


def _add_input_options(p):
    """One input and how it is read (reconstruct, localize)."""
    from rvggt_jax.arguments import InputPath, deprecated_alias

    p.add_argument(
        "input",
        type=InputPath,
        help="video file (anything OpenCV opens), image folder, glob pattern, or a live source: a camera index (0), "
        "a device (/dev/video0) or a stream URL (rtsp://, http:// MJPEG, ...)",
    )
    _add_model_and_sampling_options(p)
    p.add_argument(
        "--duration", type=float, default=None, help="live sources: stop after this many seconds (or Ctrl-C)"
    )
    deprecated_alias(p, "--width", str)


def _add_model_and_sampling_options(p):
    """The weights, and which frames of an input the model sees at which size (reconstruct,
    localize, batch)."""
    from rvggt_jax.arguments import InputPath, add_size_argument
    from rvggt_jax.config import DEFAULT_WIDTH

    p.add_argument(
        "--weights",
        type=InputPath,
        required=True,
        help="converted .safetensors, the official .pth/.safetensors, or 'synthetic' (the small model trained here "
        "on procedural rooms, shipped in the package; not the official model)",
    )
    p.add_argument(
        "--config", type=InputPath, default=None, help="model config JSON (only for non-standard checkpoints)"
    )
    p.add_argument("--every", type=int, default=1, help="keep every k-th frame")
    p.add_argument("--fps", type=float, default=None, help="sample a video at about this rate")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many (sampled) frames of an input")
    add_size_argument(
        p,
        None,
        f"model input width W, a multiple of 14 (default: the model's own, {DEFAULT_WIDTH} for the official one as "
        "its preprocessing, 112 for --weights synthetic; the height follows the aspect ratio, rounded to a multiple "
        "of 14 and cropped to at most the width)",
    )


def _add_viewer_options(p):
    g = p.add_argument_group("viewer")
    g.add_argument("--view", action="store_true", help="serve the viewer while the video streams (rvggt view's)")
    g.add_argument(
        "--rerun",
        default=None,
        help="also write a Rerun recording (FILE.rrd), or stream it live to a Rerun viewer at "
        "rerun+http://HOST:PORT/proxy (pip install 'rvggt-jax[rerun]')",
    )
    g.add_argument("--view-port", type=int, default=8080, help="the viewer's port (default 8080)")
    g.add_argument("--view-host", default="127.0.0.1", help="the viewer's interface (default 127.0.0.1)")


def _add_output_options(p, state_files: bool = True):
    from rvggt_jax.app.output_options import add_output_options
    from rvggt_jax.arguments import InputPath

    g = p.add_argument_group("outputs")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--overwrite", action="store_true", help="write into an existing output folder")
    add_output_options(g)
    g.add_argument(
        "--intrinsics",
        default=None,
        help="fx,fy,cx,cy in input pixels, the camera's known intrinsics: every export carries them (cameras.json, "
        "COLMAP, transforms.json, GLB, viewer, Rerun) and the depth is unprojected with them (implies --points depth)",
    )
    g.add_argument(
        "--intrinsics-file",
        type=InputPath,
        default=None,
        help="known intrinsics per frame, in input pixels, as --intrinsics: a COLMAP cameras.txt/.bin (several cameras "
        "map to frames by name through the images.txt/.bin beside it) or JSON ({fx,fy,cx,cy}; {frames: [{file_path, "
        "fx...}]}, nerfstudio's transforms.json as is; or a list, one per input frame)",
    )
    g.add_argument(
        "--strict", action="store_true", help="a video that stops decoding before its frame count is an error"
    )
    if not state_files:
        return
    g.add_argument("--save-state", default=None, help="write the stream state here at the end")
    g.add_argument("--resume", type=InputPath, default=None, help="continue from a state saved with --save-state")
    g.add_argument(
        "--map",
        type=InputPath,
        default=None,
        help="continue a map saved with --save-state from another input (a second walk through the same place): "
        "this input's frames are numbered after the map's, retrieve from its history as from their own, and every "
        "export is in the map's world frame; --save-state then holds both",
    )


class _Parser(argparse.ArgumentParser):
    """argparse's own errors (a missing or malformed flag) as the tool's: one line, exit 2,
    pointing at --help (argparse prints the whole usage first)."""

    def error(self, message: str):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """The command line's form of a library warning: "warning: ..." on stderr, one line."""
    print(f"warning: {message}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    """The `rvggt` command line: one subcommand per job."""
    import rvggt_jax

    ap = _Parser(prog="rvggt", description="Streaming 3D reconstruction (RetrieveVGGT in JAX)")
    ap.add_argument("--version", action="version", version=f"rvggt {rvggt_jax.__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_reconstruct(sub)
    _add_localize(sub)
    _add_batch(sub)
    _add_demo(sub)
    _add_view(sub)
    _add_build_kernels(sub)
    from rvggt_jax.app.train_command import add_train_parser

    add_train_parser(sub)
    from weights_convert.__main__ import DESCRIPTION, add_arguments
    from weights_convert.__main__ import main as convert_main

    c = sub.add_parser(
        "convert", help="convert the official checkpoint (same as python -m weights_convert)", description=DESCRIPTION
    )
    add_arguments(c)
    c.set_defaults(run=lambda a: convert_main(args=a))
    return ap


def _add_reconstruct(sub) -> None:
    from rvggt_jax.arguments import add_stream_arguments
    from rvggt_jax.config import DEFAULT_CAPACITY

    r = sub.add_parser("reconstruct", help="reconstruct a video, an image folder or a glob")
    _add_input_options(r)
    add_stream_arguments(
        r,
        capacity=None,
        capacity_help=f"history slots kept on the device (default: the most, up to {DEFAULT_CAPACITY}, whose state "
        "fits half of the memory this process may use; the run prints a slot's size, from the state's own shapes; "
        "a resumed run keeps its state's)",
    )
    _add_output_options(r)
    _add_viewer_options(r)
    r.set_defaults(run=cmd_reconstruct)


def _add_localize(sub) -> None:
    from rvggt_jax.arguments import InputPath
    from rvggt_jax.config import ATTENTION

    lo = sub.add_parser(
        "localize",
        help="localise every frame of an input against a saved map (--save-state), leaving the map as it is",
        description="Each frame is streamed as the map's next frame without being stored: its camera, depth and "
        "points come out in the map's world frame and retrieval.json names the map frames it retrieved. The "
        "map's stream options are used; live sources work (a camera tracked against a saved map).",
    )
    lo.add_argument("map_file", metavar="MAP", type=InputPath, help="a state saved with rvggt reconstruct --save-state")
    _add_input_options(lo)
    lo.add_argument(
        "--attention", choices=ATTENTION, default="auto", help="how the attention is computed (as rvggt reconstruct)"
    )
    _add_output_options(lo, state_files=False)
    _add_viewer_options(lo)
    lo.set_defaults(run=cmd_localize, save_state=None, resume=None, map=None, capacity=None)


def _add_batch(sub) -> None:
    from rvggt_jax import processes
    from rvggt_jax.arguments import InputPath, add_stream_arguments
    from rvggt_jax.config import DEFAULT_CAPACITY

    b = sub.add_parser(
        "batch",
        help="reconstruct many inputs, one output folder each, over one or many processes (jax.distributed)",
    )
    b.add_argument("inputs", nargs="+", type=InputPath, help="inputs, globs, or a .txt file listing one input per line")
    _add_model_and_sampling_options(b)
    add_stream_arguments(
        b,
        capacity=None,
        capacity_help=f"history slots of each stream (default: the most, up to {DEFAULT_CAPACITY}, that fit half "
        "of the memory)",
    )
    _add_output_options(b)
    processes.add_process_arguments(b)
    b.set_defaults(run=cmd_batch)


def _add_demo(sub) -> None:
    from rvggt_jax.app.output_options import parser_defaults

    d = sub.add_parser(
        "demo", help="the whole pipeline on a rendered room, with the small model trained here (--weights synthetic)"
    )
    d.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    d.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier demo there")
    d.add_argument("--frames", type=int, default=24, help="frames of the rendered walk (default 24)")
    d.set_defaults(run=cmd_demo, **{**parser_defaults(), "chunk": 4})


def _add_view(sub) -> None:
    v = sub.add_parser("view", help="open an output folder of rvggt reconstruct in a web viewer (viser)")
    v.add_argument("out_dir", help="a folder written by rvggt reconstruct or rvggt demo")
    v.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1; 0.0.0.0 for all)")
    v.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if taken)")
    v.add_argument(
        "--max-points",
        type=int,
        default=1_000_000,
        help="points drawn at most (default 1,000,000: viser slows past that)",
    )
    v.set_defaults(run=cmd_view)


def _add_build_kernels(sub) -> None:
    from rvggt_jax.arguments import add_size_argument

    k = sub.add_parser(
        "build-kernels",
        help="build the CPU attention kernel ahead of time (else built on first use) and optionally "
        "measure what --attention auto picks for a model and frame size",
    )
    k.add_argument(
        "--march", nargs="+", default=None, help="-march targets (default native, or $RVGGT_CPU_FLASH_MARCH)"
    )
    k.add_argument("--measure", default=None, help="a preset (full, mid, tiny, small) to measure 'auto' for")
    add_size_argument(k, None, "frame size HxW for --measure (default: the preset's size)")
    k.add_argument("--top-k", type=int, default=47, help="the budget's top-k for --measure (default 47)")
    k.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="the stream dtype for --measure")
    k.set_defaults(run=cmd_build_kernels)


def main(argv: list[str] | None = None) -> int:
    """`rvggt ARGS`: the exit code (0 done, 1 a bug of ours, 2 the input or the machine,
    128 + N a signal's abort); errors are one line on stderr."""
    warnings.showwarning = _one_line_warning
    ap = build_parser()
    args = ap.parse_args(argv)
    from rvggt_jax import reading

    reading.forget_inputs()  # this command's inputs are what it reads from here on
    from rvggt_jax.app import InternalError, UserError, compile_cache

    compile_cache.enable()
    from rvggt_jax.stream import CapacityError

    try:
        return args.run(args)
    except (UserError, CapacityError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except InternalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:  # a second signal (its number on the exception), or Ctrl-C outside a run
        print("\naborted (every file written is complete; see run.json if one was written)", file=sys.stderr)
        return 128 + getattr(e, "signum", 2)
    except OSError as e:  # the machine: a full disk, a vanished folder (before a run recorded anything)
        print(f"error: {e.strerror or e}" + (f": {e.filename}" if e.filename else ""), file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - device memory: one line, not a traceback
        if "RESOURCE_EXHAUSTED" in str(e) or isinstance(e, MemoryError):
            print(
                "error: out of memory on the device or host; use a smaller --capacity or --size "
                "(the stream memory estimate is printed at the start)",
                file=sys.stderr,
            )
            return 2
        raise


def run() -> None:
    """The `rvggt` program: `main`, then exit with its code. A Ctrl-C that Python handles
    only once the command is done (a signal is handled where Python next runs, which can be
    the interpreter's shutdown) is ignored then: the files are written, and it would only
    print a traceback from an exit handler."""
    import signal

    code = 1  # if main raises (a bug of ours: its traceback is printed)
    try:
        code = main()
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        rerun_log = sys.modules.get("rvggt_jax.app.rerun_log")
        if rerun_log is not None and rerun_log.undelivered():
            # A viewer that never read the recording: the SDK would wait for it at the
            # interpreter's exit without end. Every file is written; end without that teardown.
            if sys.exc_info()[1] is not None:
                import traceback

                traceback.print_exc()
            for stream in (sys.stdout, sys.stderr):
                try:
                    stream.flush()
                except (OSError, ValueError):  # a closed or broken pipe: nothing more to say
                    pass
            os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
