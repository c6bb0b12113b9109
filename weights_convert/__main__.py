"""python -m weights_convert SRC DST [--config CONFIG.json]"""

import argparse
import sys
from pathlib import Path

from rvggt_jax.config import ModelConfig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m weights_convert",
        description="Convert the official StreamVGGT checkpoint (.pth or .safetensors) "
        "to an rvggt_jax .safetensors file. torch is not needed.",
    )
    ap.add_argument("src", help="official checkpoint (checkpoints.pth or .safetensors)")
    ap.add_argument("dst", help="output .safetensors file")
    ap.add_argument("--config", help="model config JSON (only for non-standard model sizes)")
    ap.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    from weights_convert.convert import ConversionError, convert_file
    from weights_convert.torch_pickle import UnsafeCheckpointError

    dst = Path(args.dst)
    try:
        if dst.exists() and not args.overwrite:
            raise ValueError(f"{dst} exists (pass --overwrite to replace it)")
        cfg = ModelConfig.from_json(args.config) if args.config else None
        cfg = convert_file(args.src, dst, cfg, show_progress=not args.quiet)
    except ConversionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (UnsafeCheckpointError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {dst} (embed_dim {cfg.embed_dim}, depth {cfg.depth})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
