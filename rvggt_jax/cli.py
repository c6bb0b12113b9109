"""The `rvggt` command."""

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="rvggt", description="Streaming 3D reconstruction (RetrieveVGGT in JAX)")
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="run the pipeline on a built-in synthetic sequence with a tiny random model")
    d.add_argument("--out", default=None, help="folder for outputs.npz (default: print only)")
    d.add_argument("--frames", type=int, default=12)
    c = sub.add_parser("convert", help="convert the official checkpoint (same as python -m weights_convert)")
    c.add_argument("rest", nargs=argparse.REMAINDER)
    args = ap.parse_args(argv)
    if args.command == "demo":
        if args.frames < 1:
            print("error: --frames must be >= 1", file=sys.stderr)
            return 2
        from rvggt_jax.demo import run_demo

        run_demo(args.out, args.frames)
        return 0
    from weights_convert.__main__ import main as convert_main

    return convert_main(args.rest)


if __name__ == "__main__":
    sys.exit(main())
