"""Parity commands against the official PyTorch outputs (stable interface).

  python -m experiments.parity stream --checkpoint CKPT --config CONFIG.json \
      --frames IN.npz --out OUT.npz [--dtype float32|bfloat16] \
      [--policy full|segment|segment-paper|topk|window|uniform|random] [--top-k K] \
      [--anchor A] [--threshold mean|mean+0.3std|mean+0.6std] [--capacity C]

reads `frames` ([T, 3, H, W] float32 in [0, 1]) from IN.npz, streams them, writes the
five outputs (frame axis first) and `selected` (int32 [T, A+K]: the history frame
numbers each frame attended to, ascending, -1 padded; [T, C] for policy full) to
OUT.npz and, when IN.npz also holds the outputs, prints the max relative error of
each (max |ours - ref| / max |ref|) and the elementwise check's worst ratio
(`ELEMENTWISE`), and exits 1 if either fails. Without
--policy the stream is full-cache StreamVGGT.

  python -m rvggt_jax.parity layers --checkpoint CKPT --config CONFIG.json \
      --frames IN.npz --official LAYERS.npz [stream options as above]

when a parity check fails: streams IN.npz keeping every aggregator layer's tokens and
compares them, layer by layer, with the official model's (LAYERS.npz, written by
`experiments/official_runner.py run --dump-layers`); prints each layer's max relative
error and the first layer (and frame) above 1e-4, exit 1; if every layer matches, it
checks the heads' outputs in LAYERS.npz, so the fault is located either way.

  python -m experiments.parity selection --cases FILE.jsonl

runs every case of the official selection record through the jitted policy and
prints `N passed, M failed` (exit 1 on any failure).

  python -m experiments.parity spatial --trace FILE.json

feeds the trace's poses through our spatial memory (pose_reading "reference") and
checks every snapshot: every frame's cell, the tombstoned set, the grid origin and
size; prints `N passed, M failed` over the snapshots.

  python -m experiments.parity metrics --inputs FILE.npz --expected FILE.json

recomputes the official evaluation metrics on the synthetic inputs and compares them
with the official values (tolerances of the fixtures README: depth and pose metrics
1e-4 relative, Acc/Comp 1% relative, NC 1e-3 absolute); prints `N passed, M failed`
over all compared values. Input errors: one line, exit 2.
"""

import argparse
import functools
import sys
from pathlib import Path

import jax
import numpy as np
from numpy.typing import ArrayLike

from rvggt_jax.errors import UserError
from rvggt_jax.files import atomic_write, npz_bytes

TOLERANCE = 1e-4  # the fixtures README's: max |ours - ref| / max |ref| per output array
# Our own computations against each other (the same relative measure):
REORDERED = 1e-5  # one function in another summation order (clip form vs stream, a backend vs xla's gradient)
GRADIENTS_AGREE = 1e-4  # the gradients of two forms of one loss (the clip form vs the stream)

# Beside it, elementwise: |ours - ref| <= atol + rtol * |ref| for every value (float32 on
# CPU). The global check normalises by the largest value, so on a wide-range output it
# cannot see an error on the small ones; this one can. Measured on the three stream
# fixtures (56x70 full, 392x518 full, 56x70 retrieval): the largest |d| / |ref| is
# 2.8e-6 on depth, 1.4e-6 on the confidences; pose_enc and world_points have values
# near 0 (quaternion components, points near the camera plane), where |d| reaches
# 4.4e-6 and 2.6e-6 beyond rtol 1e-5: an atol there, 28x (pose) to 2500x (points) below
# the global check's bound. With these, the worst value of an output is at 0.06
# (depth_conf) to 0.23 (pose_enc) of its tolerance on an AVX-512 Xeon, 0.35 (pose_enc)
# under AVX2 emulation (docs/parity.md).
ELEMENTWISE = {  # output: (rtol, atol)
    "pose_enc": (2e-5, 2e-5),
    "depth": (2e-5, 0.0),
    "depth_conf": (2e-5, 0.0),
    "world_points": (2e-5, 2e-5),
    "world_points_conf": (2e-5, 0.0),
}


def max_relative_error(ours: ArrayLike, ref: ArrayLike) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        return float("inf")
    return float(np.max(np.abs(ours - ref)) / max(np.max(np.abs(ref)), 1e-30))


def elementwise_excess(name: str, ours: ArrayLike, ref: ArrayLike) -> tuple[float, tuple[int, ...] | None]:
    """(the worst ratio |ours - ref| / (atol + rtol |ref|) over the values of output
    `name`, where above 1 fails; the index of that value). NaN where either is NaN
    counts as a failure unless both are."""
    rtol, atol = ELEMENTWISE[name]
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        return float("inf"), None
    both_nan = np.isnan(ours) & np.isnan(ref)
    ratio = np.abs(ours - ref) / np.maximum(atol + rtol * np.abs(ref), 1e-300)
    ratio = np.where(both_nan, 0.0, np.nan_to_num(ratio, nan=np.inf))
    worst = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    return float(ratio[worst]), tuple(int(i) for i in worst)


def compare_outputs(ours: dict, ref, names) -> list[str]:
    """The failures (one line each) of outputs `names` of `ours` against `ref` (any
    mapping of arrays): the global check and the elementwise one."""
    failures = []
    for name in names:
        err = max_relative_error(ours[name], ref[name])
        if not err < TOLERANCE:
            failures.append(f"{name}: max |d| / max |ref| {err:.3e} (tolerance {TOLERANCE:g})")
        excess, where = elementwise_excess(name, ours[name], ref[name])
        if not excess <= 1.0:
            rtol, atol = ELEMENTWISE[name]
            got = np.asarray(ours[name])[where] if where is not None else None
            failures.append(
                f"{name}: at {where} ours {got} vs ref {np.asarray(ref[name])[where] if where else None}, "
                f"{excess:.2f}x over rtol {rtol:g} + atol {atol:g}"
            )
    return failures


def cmd_stream(args: argparse.Namespace) -> int:
    import jax.numpy as jnp

    import rvggt_jax
    from rvggt_jax.arguments import stream_options
    from rvggt_jax.stream import PREDICTIONS

    cfg = rvggt_jax.ModelConfig.from_json(args.config) if args.config else None
    cfg, params = rvggt_jax.load(args.checkpoint, cfg)
    data = np.load(args.frames)
    if "frames" not in data.files:
        raise ValueError(f"{args.frames} has no 'frames' array")
    frames = np.asarray(data["frames"], np.float32)
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be [T, 3, H, W], got {frames.shape}")
    cfg.check_image_size(*frames.shape[2:])
    options = stream_options(args)
    _, out = rvggt_jax.stream(
        params, jnp.asarray(frames.transpose(0, 2, 3, 1)), cfg=cfg, options=options, capacity=args.capacity
    )
    arrays = {k: np.asarray(out[k]) for k in PREDICTIONS}
    arrays["selected"] = np.asarray(out["selected"], np.int32)
    atomic_write(Path(args.out), npz_bytes(arrays))
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v.shape}" for k, v in arrays.items()))
    failed = 0
    for k in PREDICTIONS:
        if k in data.files:
            err = max_relative_error(arrays[k], data[k])
            excess, _ = elementwise_excess(k, arrays[k], data[k])
            ok = err <= TOLERANCE and excess <= 1.0
            failed += not ok
            print(f"{k:18s} max rel err {err:.3e}  elementwise {excess:.2f} of its tolerance  {'ok' if ok else 'FAIL'}")
    return 1 if failed else 0


@functools.partial(jax.jit, static_argnames=("cfg", "options"))
def _scan_with_layers(params, state, frames, cfg, options):
    from rvggt_jax.stream import step_with_layers

    def body(state, image):
        state, out, layers = step_with_layers(params, state, image, cfg=cfg, options=options)
        return state, (out, layers)

    return jax.lax.scan(body, state, frames)[1]


def layer_tokens(params, frames, *, cfg, options) -> tuple[np.ndarray, dict]:
    """Every aggregator layer's tokens float32 [T, L, P, 2C] of frames [T, H, W, 3] (one
    jitted scan of `stream.step_with_layers`) and the stream's outputs {name: [T, ...]}."""
    import jax.numpy as jnp

    from rvggt_jax.state import init_state
    from rvggt_jax.stream import resolve_options

    frames = jnp.asarray(frames, jnp.float32)
    t, h, w, _ = frames.shape
    options = resolve_options(options, cfg, (h, w), t)
    state = init_state(cfg, (h, w), t, options.kv_dtype)
    out, layers = _scan_with_layers(params, state, frames, cfg, options)
    return np.asarray(layers), {name: np.asarray(out[name]) for name in ("pose_enc", "depth", "world_points")}


def first_departure(ours: np.ndarray, official: np.ndarray) -> tuple[list[float], int | None]:
    """Per layer, max |ours - official| / max |official| over every frame and token of
    layer tokens [T, L, P, 2C]; and the first layer above TOLERANCE (None if none is)."""
    if ours.shape != official.shape:
        raise ValueError(f"layer tokens of shape {ours.shape} vs the official {official.shape}")
    errors = [max_relative_error(ours[:, i], official[:, i]) for i in range(ours.shape[1])]
    first = next((i for i, e in enumerate(errors) if not e < TOLERANCE), None)
    return errors, first


def cmd_layers(args: argparse.Namespace) -> int:
    import rvggt_jax
    from rvggt_jax.arguments import stream_options

    cfg = rvggt_jax.ModelConfig.from_json(args.config) if args.config else None
    cfg, params = rvggt_jax.load(args.checkpoint, cfg)
    frames = np.asarray(np.load(args.frames)["frames"], np.float32).transpose(0, 2, 3, 1)
    official = np.load(args.official)
    if "layer_tokens" not in official.files:
        raise ValueError(f"{args.official} has no 'layer_tokens' (experiments/official_runner.py run --dump-layers)")
    ours, outputs = layer_tokens(params, frames, cfg=cfg, options=stream_options(args))
    errors, first = first_departure(ours, official["layer_tokens"])
    for i, err in enumerate(errors):
        print(f"layer {i:3d}  max rel err {err:.3e}  {'ok' if err < TOLERANCE else 'DEPARTS'}")
    if first is not None:
        frame_errors = [
            max_relative_error(ours[t, first], official["layer_tokens"][t, first]) for t in range(len(ours))
        ]
        frame = next(t for t, e in enumerate(frame_errors) if not e < TOLERANCE)
        print(f"first departs at layer {first} (frame {frame}): look at that layer's frame and global block")
        return 1
    heads = [n for n in outputs if n in official.files and not max_relative_error(outputs[n], official[n]) < TOLERANCE]
    print("every layer matches" + (f"; the heads depart: {', '.join(heads)}" if heads else ", and the heads too"))
    return 1 if heads else 0


def _all_policies(cfgs: tuple):
    """One jitted program running each setting's vmapped policy on its own batch (a tuple
    of (scores, live, frame_ids, num_history) per setting, all of one shape): one compile
    for every setting. The official record's 24 settings: 11.6 s, against 24.5 s compiled
    one by one (AMD EPYC, 2 cores)."""
    import jax

    from rvggt_jax.retrieval import select_mask

    def run(batches):
        return [jax.vmap(functools.partial(select_mask, cfg))(*batch) for cfg, batch in zip(cfgs, batches)]

    return jax.jit(run)


def run_selection_cases(cases: list[dict]) -> list[list[int]]:
    """[(case, selected list)] for official selection cases, one compile for all.

    Cases with the same settings are padded to one length and run as one vmapped call
    of the policy, every setting's call in one jitted program (`_all_policies`).
    """
    import jax.numpy as jnp

    from rvggt_jax.retrieval import RetrievalConfig

    groups = {}
    for i, c in enumerate(cases):
        cfg = RetrievalConfig(
            policy="segment" if c["segment_sampling"] else "topk",
            top_k=int(c["top_k"]),
            anchor=int(c["anchor"]),
            threshold=c["threshold_mode"],
        )
        groups.setdefault(cfg, []).append(i)
    # Every setting's batch has one shape (padded rows select nothing): equal shapes make
    # many of the settings' kernels the same, which XLA compiles once.
    width = max(8, 1 << (max(len(c["scores"]) for c in cases) - 1).bit_length())
    rows = max(len(idx) for idx in groups.values())
    batches = []
    for idx in groups.values():
        scores = np.zeros((rows, width), np.float32)
        frame_ids = np.full((rows, width), -1, np.int32)
        live = np.zeros((rows, width), bool)
        n_hist = np.zeros((rows,), np.int32)
        for row, i in enumerate(idx):
            n = len(cases[i]["scores"])
            scores[row, :n] = cases[i]["scores"]
            frame_ids[row, :n] = np.arange(n)
            live[row, :n] = True
            live[row, [d for d in cases[i]["deleted"] if 0 <= d < n]] = False
            n_hist[row] = n
        batches.append(tuple(map(jnp.asarray, (scores, live, frame_ids, n_hist))))
    masks = _all_policies(tuple(groups))(batches)
    results = [None] * len(cases)
    for idx, mask in zip(groups.values(), masks):
        mask = np.asarray(mask)
        for row, i in enumerate(idx):
            results[i] = np.nonzero(mask[row])[0].tolist()
    return results


def cmd_selection(args: argparse.Namespace) -> int:
    import json

    lines = Path(args.cases).read_text().splitlines()
    try:
        cases = [json.loads(line) for line in lines if line.strip()]
    except json.JSONDecodeError as e:
        raise ValueError(f"{args.cases}: not JSON lines ({e})") from None
    if not cases:
        raise ValueError(f"{args.cases}: no cases")
    got = run_selection_cases(cases)
    failed = [i for i, (c, g) in enumerate(zip(cases, got)) if g != sorted(c["selected"])]
    for i in failed[:10]:
        print(f"case {i} ({cases[i].get('kind')}, top_k {cases[i]['top_k']}): got {got[i]} want {cases[i]['selected']}")
    print(f"{len(cases) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


def check_spatial_trace(trace: dict) -> list[tuple[int, list[str]]]:
    """[(snapshot frame count, list of problems)] for the official spatial-memory trace."""
    import jax

    from rvggt_jax.spatial import SpatialConfig, replay_poses

    p = trace["params"]
    if not p.get("auto_grid", True):
        raise ValueError("only the automatic bounding-box grid is supported")
    cfg = SpatialConfig(
        pose_aware=True,
        grid_k=p["grid_k"],
        dir_bins=p["n_dir_bins"],
        warmup=p["warmup"],
        grid_update=p["grid_update_interval"],
        compression_interval=p["compression_interval"],
        protect_recent=p["protect_recent"],
        cap_ratio=p["region_cap_ratio"],
        delete_ratio=p["delete_ratio"],
        min_kv_ratio=p["min_kv_ratio"],
    )
    poses = np.asarray(trace["poses_T_quat_fov"], np.float32)
    out = jax.jit(lambda x: replay_poses(cfg, x, int(p["anchor_frames"])))(poses)
    out = {k: np.asarray(v) for k, v in out.items()}
    results = []
    for snap in trace["trace"]:
        n = int(snap["after_frames"])
        i = n - 1
        problems = []
        cells = out["cell"][i][:n].tolist()
        wrong = [f for f, (a, b) in enumerate(zip(cells, snap["cell_per_frame"])) if a != b]
        if wrong or len(snap["cell_per_frame"]) != n:
            problems.append(f"cells differ for frames {wrong[:8]}")
        deleted = np.nonzero(out["tombstoned"][i])[0].tolist()
        if deleted != sorted(snap["deleted"]):
            problems.append(f"tombstones: got {len(deleted)}, want {len(snap['deleted'])}")
        if snap["grid_size"] is None:
            if out["grid_size"][i] != 0:
                problems.append("grid set too early")
        elif (
            abs(out["grid_size"][i] - snap["grid_size"]) > 1e-5 * snap["grid_size"]
            or np.abs(out["grid_origin"][i] - np.asarray(snap["grid_origin"])).max() > 1e-5
        ):
            problems.append("grid origin/size differ")
        results.append((n, problems))
    return results


def cmd_spatial(args: argparse.Namespace) -> int:
    import json

    try:
        trace = json.loads(Path(args.trace).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{args.trace}: not JSON ({e})") from None
    results = check_spatial_trace(trace)
    failed = [(n, p) for n, p in results if p]
    for n, problems in failed:
        print(f"after {n} frames: " + "; ".join(problems))
    print(f"{len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


FLOAT32_EPS = float(np.finfo(np.float32).eps)


def check_metrics(inputs: dict, expected: dict) -> list[tuple[str, float, float, bool, str]]:
    """[(name, got, want, ok, rule)] for every official metric value in `expected`.

    One rule needs saying: a value smaller than float32's machine epsilon (in these
    fixtures only the Log RMSE of a perfect prediction, 3.9e-8) is the rounding noise
    of the float32 log implementation (the official code calls torch.log on float32,
    i.e. MKL's vsLn), which NumPy cannot reproduce bit for bit; it is compared with an
    absolute tolerance of float32 epsilon instead of a relative one, and reported so.
    """
    from rvggt_jax.eval.depth_metrics import METRIC_NAMES, depth_metrics
    from rvggt_jax.eval.pose_metrics import pose_metrics
    from rvggt_jax.eval.recon_metrics import reconstruction_metrics

    rows = []

    def compare(name, got, want, rel=None, abs_=None):
        if rel is not None:
            ok, rule = abs(got - want) <= rel * abs(want), f"rel <= {rel:g}"
            if not ok and abs(want) < FLOAT32_EPS:
                ok, rule = abs(got - want) <= FLOAT32_EPS, "abs <= float32 eps (value below float32 resolution)"
        else:
            ok, rule = abs(got - want) <= abs_, f"abs <= {abs_:g}"
        rows.append((name, float(got), float(want), bool(ok), rule))

    for exp in expected.get("recon", []):
        i = exp["case"]
        got = reconstruction_metrics(
            inputs[f"recon{i}_camera_pose_c2w"],
            inputs[f"recon{i}_gt_pts3d_world"],
            inputs[f"recon{i}_valid_mask"],
            inputs[f"recon{i}_pred_pts3d"],
        )
        for k in ("acc", "acc_med", "comp", "comp_med"):
            compare(f"recon{i}.{k}", got[k], exp[k], rel=1e-2)
        for k in ("nc1", "nc2", "nc1_med", "nc2_med", "nc"):
            compare(f"recon{i}.{k}", got[k], exp[k], abs_=1e-3)
    for exp in expected.get("depth", []):
        i = exp["case"]
        got = depth_metrics(inputs[f"depth{i}_pred"], inputs[f"depth{i}_gt"], max_depth=70, align="scale")
        for k in (*METRIC_NAMES, "valid_pixels"):
            compare(f"depth{i}.{k}", got[k], exp[k], rel=1e-4)
    for exp in expected.get("pose", []):
        i = exp["case"]
        got = pose_metrics(inputs[f"pose{i}_pose_enc"], inputs[f"pose{i}_gt_c2w"])
        for k in ("ate", "rpe_trans", "rpe_rot"):
            compare(f"pose{i}.{k}", got[k], exp[k], rel=1e-4)
    return rows


def cmd_metrics(args: argparse.Namespace) -> int:
    import json

    try:
        inputs = dict(np.load(args.inputs))
        expected = json.loads(Path(args.expected).read_text())
    except (json.JSONDecodeError, ValueError) as e:
        raise ValueError(f"cannot read the metric fixtures: {e}") from None
    rows = check_metrics(inputs, expected)
    failed = [r for r in rows if not r[3]]
    for name, got, want, ok, rule in rows:
        if not ok or "eps" in rule:
            print(f"{name:24s} got {got:.9g} want {want:.9g}  {'ok' if ok else 'FAIL'} ({rule})")
    print(f"{len(rows) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    from rvggt_jax.arguments import add_stream_arguments

    ap = argparse.ArgumentParser(prog="python -m experiments.parity")
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("stream", help="stream frames and compare with reference outputs")
    s.add_argument("--checkpoint", required=True, help=".pth, .safetensors or converted file")
    s.add_argument("--config", help="model config JSON (needed for non-standard official checkpoints)")
    s.add_argument("--frames", required=True, help="npz with 'frames' [T, 3, H, W]")
    s.add_argument("--out", required=True, help="output npz")
    add_stream_arguments(s, capacity=None, bounded=False, dtype="float32", policy="full")
    s.set_defaults(run=cmd_stream)
    ly = sub.add_parser("layers", help="which aggregator layer first departs from the official model")
    ly.add_argument("--checkpoint", required=True, help=".pth, .safetensors or converted file")
    ly.add_argument("--config", help="model config JSON (needed for non-standard official checkpoints)")
    ly.add_argument("--frames", required=True, help="npz with 'frames' [T, 3, H, W]")
    ly.add_argument(
        "--official",
        required=True,
        help="npz with the official 'layer_tokens' [T, L, P, 2C] (experiments/official_runner.py run --dump-layers)",
    )
    add_stream_arguments(ly, capacity=None, bounded=False, dtype="float32", policy="full")
    ly.set_defaults(run=cmd_layers)
    c = sub.add_parser("selection", help="check the selection policies against official cases")
    c.add_argument("--cases", required=True, help="selection_cases.jsonl")
    c.set_defaults(run=cmd_selection)
    m = sub.add_parser("spatial", help="check the spatial memory against an official trace")
    m.add_argument("--trace", required=True, help="spatial_memory_trace.json")
    m.set_defaults(run=cmd_spatial)
    e = sub.add_parser("metrics", help="check the evaluation metrics against official values")
    e.add_argument("--inputs", required=True, help="metrics_inputs.npz")
    e.add_argument("--expected", required=True, help="metrics_expected.json")
    e.set_defaults(run=cmd_metrics)
    args = ap.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, OSError, KeyError, UserError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
