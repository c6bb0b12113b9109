"""python -m weights_convert SRC DST [--config CONFIG.json]"""

import argparse
import sys
from pathlib import Path

from rvggt_jax.arguments import InputPath, input_paths
from rvggt_jax.config import config_from_file


def add_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The converter's arguments (shared by `rvggt convert`)."""
    ap.add_argument("src", type=InputPath, help="official checkpoint (checkpoints.pth or .safetensors)")
    ap.add_argument("dst", help="output .safetensors file")
    ap.add_argument("--config", type=InputPath, help="model config JSON (only for non-standard model sizes)")
    ap.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


DESCRIPTION = (
    "Convert the official StreamVGGT checkpoint (.pth or .safetensors) to an rvggt_jax .safetensors file. "
    "torch is not needed."
)


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    if args is None:
        ap = add_arguments(argparse.ArgumentParser(prog="python -m weights_convert", description=DESCRIPTION))
        args = ap.parse_args(argv)
    from rvggt_jax.errors import UserError
    from rvggt_jax.files import guarded_by
    from rvggt_jax.output_folder import OutputFolder
    from rvggt_jax.porting.convert import ConversionError, convert_file
    from rvggt_jax.porting.torch_pickle import UnsafeCheckpointError
    from rvggt_jax.reading import check_regular

    dst = Path(args.dst)
    try:
        if dst.is_dir():
            raise ValueError(f"{dst} is a folder; give the converted file's name")
        if dst.exists() and not args.overwrite:
            raise ValueError(f"{dst} exists (pass --overwrite to replace it)")
        cfg = config_from_file(args.config) if args.config else None
        check_regular(args.src, "checkpoint")  # missing, a folder, a FIFO: one line (a UserError), never a wait
        # The destination goes through the tool's output guard: never the checkpoint or the
        # config themselves, whatever the spelling (sub/../X), link or hard link.
        folder = OutputFolder(dst.parent, inputs=input_paths(args))
        with guarded_by(folder.check):
            cfg = convert_file(args.src, dst, cfg, show_progress=not args.quiet)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ConversionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (UnsafeCheckpointError, ValueError, OSError) as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - whatever a damaged file makes the reader raise: one line
        print(f"error: cannot convert {args.src}: {type(e).__name__}: {e}".splitlines()[0], file=sys.stderr)
        return 2
    print(f"wrote {dst} (embed_dim {cfg.embed_dim}, depth {cfg.depth})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
