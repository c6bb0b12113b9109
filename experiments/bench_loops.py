"""The paper's claim on long loops: does retrieval beat a sliding window at the same budget?

  python -m experiments.bench_loops --weights synthetic --lengths 100 200 400 --out runs/loops

Renders one procedural room per length, walked as a loop `--laps` times (so every part of
it is revisited), streams it with each policy and budget (anchor 1 + top_k), and scores
every run against the exact ground truth:
  depth: per-frame median-scaled AbsRel and delta < 1.25;
  pose: Sim(3) ATE and RPE (translation over the cameras' RMS spread; rotation, degrees);
  reconstruction: accuracy and completion (metres) of the predicted world points after the
    camera-centre Sim(3) alignment;
  cost: ms a frame at steady state (the compile excluded by a warm-up stream) and the
    state's bytes;
  retrieval: the revisit hit rate, the share of frames past the first lap that attend to
    at least one earlier-lap frame within 10 % of the spread and 30 degrees of their own
    camera (what retrieval is for; the window can never score there).
Memory: unbounded (capacity = the sequence, nothing evicted) and bounded (--bounded-capacity
slots, the spatial memory makes room). Writes results.json, table.md and five PNG plots
(ATE unbounded and bounded, and depth AbsRel, against length per policy; state memory and ms
a frame against length).
"""

import argparse
import json
import time
from pathlib import Path

import cv2
import jax
import numpy as np
from scipy.spatial import cKDTree

import rvggt_jax
from experiments.ship_model import machine
from rvggt_jax import checkpoint
from rvggt_jax.config import StreamOptions
from rvggt_jax.data import scenes
from rvggt_jax.driver import Chunking, stream_all
from rvggt_jax.eval.pose_metrics import umeyama_sim3
from rvggt_jax.files import atomic_write
from rvggt_jax.presets import PRESETS
from rvggt_jax.retrieval import POLICIES, RetrievalConfig
from rvggt_jax.training.validate import depth_scores, pose_scores, predicted_c2w

CHUNK = 16
POINTS = 20_000  # points per cloud for accuracy / completion


def revisit_hit_rate(selected: np.ndarray, c2w: np.ndarray, frames_per_lap: float) -> float:
    """selected: [T, N] attended history frame numbers (-1 none); c2w [T, 4, 4] truth."""
    centres, forward = c2w[:, :3, 3], c2w[:, :3, 2]
    spread = np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, -1)))
    hits, asked = 0, 0
    for t in range(int(np.ceil(frames_per_lap)), len(c2w)):
        early = np.arange(0, max(0, t - int(0.5 * frames_per_lap)))  # frames of an earlier lap
        near = early[
            (np.linalg.norm(centres[early] - centres[t], axis=-1) < 0.1 * spread)
            & (forward[early] @ forward[t] > np.cos(np.deg2rad(30)))
        ]
        if len(near) == 0:
            continue
        asked += 1
        hits += bool(np.isin(selected[t], near).any())
    return hits / max(asked, 1)


def reconstruction(points: np.ndarray, c2w_pred: np.ndarray, seq: scenes.Sequence, rng) -> dict:
    """Accuracy / completion (metres) after the camera-centre Sim(3) alignment."""
    rot, t, s = umeyama_sim3(c2w_pred[:, :3, 3], seq.c2w[:, :3, 3])
    pred = points.reshape(-1, 3).astype(np.float64)
    pred = s * pred @ rot.T + t
    T, H, W = seq.depth.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    k = seq.intrinsics
    z = seq.depth
    cam = np.stack(
        [
            (u - k[:, None, None, 0, 2]) / k[:, None, None, 0, 0] * z,
            (v - k[:, None, None, 1, 2]) / k[:, None, None, 1, 1] * z,
            z,
        ],
        -1,
    )
    gt = (np.einsum("tij,thwj->thwi", seq.c2w[:, :3, :3], cam) + seq.c2w[:, None, None, :3, 3]).reshape(-1, 3)
    pred = pred[rng.choice(len(pred), min(POINTS, len(pred)), replace=False)]
    gt = gt[rng.choice(len(gt), min(POINTS, len(gt)), replace=False)]
    acc = cKDTree(gt).query(pred)[0]
    comp = cKDTree(pred).query(gt)[0]
    return {"accuracy_m": float(np.mean(acc)), "completion_m": float(np.mean(comp))}


def run_one(params, cfg, seq, options: StreamOptions, capacity: int, frames_per_lap: float) -> dict:
    frames = seq.images.astype(np.float32) / 255.0
    keep = ("pose_enc", "depth", "world_points", "selected")
    stream_all(
        params,
        iter(frames[:CHUNK]),
        cfg=cfg,
        options=options,
        capacity=capacity,
        chunking=Chunking(chunk=CHUNK, keep=keep),
    )
    t0 = time.perf_counter()
    state, out = stream_all(
        params, iter(frames), cfg=cfg, options=options, capacity=capacity, chunking=Chunking(chunk=CHUNK, keep=keep)
    )
    ms = 1000 * (time.perf_counter() - t0) / len(frames)
    c2w = predicted_c2w(out["pose_enc"])
    row = {**depth_scores(out["depth"][..., 0], seq.depth), **pose_scores(c2w, seq.c2w)}
    row.update(reconstruction(out["world_points"], c2w, seq, np.random.default_rng(0)))
    row["revisit_hit_rate"] = revisit_hit_rate(out["selected"], seq.c2w, frames_per_lap)
    row["ms_per_frame"] = ms
    row["state_mib"] = sum(x.nbytes for x in jax.tree.leaves(state)) / 2**20
    return row


def plot(rows: list[dict], key: str, path: Path, title: str, budget: int, memory: str = "unbounded") -> None:
    """key against length, one line per policy at `budget` (full at its own), for the runs
    of `memory`: "unbounded", "bounded" or "both" (the bounded ones as lines of their own)."""
    h, w, m, legend = 440, 820, 64, 190
    img = np.full((h, w, 3), 255, np.uint8)
    series = {}
    for r in rows:
        kept = memory == "both" or (memory == "bounded") == r["bounded"] or r["policy"] == "full"
        if kept and (r["budget"] == budget or r["policy"] == "full"):
            name = r["policy"] + (" bounded" if r["bounded"] and memory == "both" else "")
            series.setdefault(name, []).append((r["length"], r[key]))
    xs = sorted({x for v in series.values() for x, _ in v})
    ys = [y for v in series.values() for _, y in v]
    if not xs:
        return
    pad = 0.05 * (max(ys) - min(ys) or max(ys) or 1.0)
    y0, y1 = max(0.0, min(ys) - pad), max(ys) + pad
    right = w - legend

    def at(x, y):
        return int(m + (x - xs[0]) / max(xs[-1] - xs[0], 1) * (right - m)), int(
            h - m - (y - y0) / (y1 - y0) * (h - 2 * m)
        )

    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (150, 150, 150)
    cv2.rectangle(img, (m, m), (right, h - m), grey, 1)
    for x in xs:  # a tick and label at each length run
        px = at(x, y0)[0]
        cv2.line(img, (px, h - m), (px, h - m + 5), grey, 1)
        cv2.putText(img, str(x), (px - 14, h - m + 20), font, 0.42, (0, 0, 0), 1)
    for k in range(5):
        y = y0 + k * (y1 - y0) / 4
        py = at(xs[0], y)[1]
        cv2.line(img, (m - 5, py), (m, py), grey, 1)
        cv2.putText(img, f"{y:.3g}", (4, py + 4), font, 0.4, (0, 0, 0), 1)
    palette = [(0, 0, 0), (200, 60, 0), (0, 140, 0), (0, 0, 200), (150, 0, 150), (0, 150, 150), (120, 120, 0)]
    palette += [(90, 90, 220), (60, 180, 60), (220, 120, 60), (0, 90, 160), (160, 160, 0), (100, 0, 60)]
    for i, (policy, pts) in enumerate(sorted(series.items())):
        colour = palette[i % len(palette)]
        line = np.array([at(x, y) for x, y in sorted(pts)], np.int32)
        cv2.polylines(img, [line], False, colour, 2, cv2.LINE_AA)
        for px, py in line:
            cv2.circle(img, (int(px), int(py)), 3, colour, -1, cv2.LINE_AA)
        cv2.line(img, (right + 12, m + 18 * i + 6), (right + 32, m + 18 * i + 6), colour, 2)
        cv2.putText(img, policy, (right + 38, m + 18 * i + 10), font, 0.45, colour, 1)
    cv2.putText(img, title, (m, m - 22), font, 0.55, (0, 0, 0), 1)
    cv2.putText(img, "frames", (right - 50, h - 12), font, 0.45, (0, 0, 0), 1)
    atomic_write(path, cv2.imencode(".png", img)[1].tobytes())


def table(rows: list[dict]) -> str:
    cols = ["abs_rel", "delta_1_25", "ate", "rpe_trans", "rpe_rot_deg", "accuracy_m", "completion_m"]
    cols += ["revisit_hit_rate", "ms_per_frame", "state_mib"]
    head = "| frames | memory | policy | budget | " + " | ".join(cols) + " |"
    lines = [head, "|" + "---|" * (4 + len(cols))]
    for r in rows:
        cells = [str(r["length"]), "bounded" if r["bounded"] else "unbounded", r["policy"], str(r["budget"])]
        cells += [f"{r[c]:.3f}" if c != "ms_per_frame" else f"{r[c]:.1f}" for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="synthetic")
    ap.add_argument("--lengths", type=int, nargs="+", default=[100, 200, 400])
    ap.add_argument("--budgets", type=int, nargs="+", default=[16], help="anchor + top_k at every length")
    ap.add_argument("--more-budgets", type=int, nargs="*", default=[8, 48], help="also these, at --budget-length")
    ap.add_argument("--budget-length", type=int, default=200)
    ap.add_argument("--policies", nargs="+", default=list(POLICIES))
    ap.add_argument("--bounded-capacity", type=int, default=64, help="slots of the bounded runs (0: none)")
    ap.add_argument("--laps", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=910_001)
    ap.add_argument("--out", default="runs/loops")
    ap.add_argument(
        "--from",
        dest="results",
        nargs="+",
        type=Path,
        help="stream nothing: the table and plots of the rows of these results.json files, "
        "all of one model (lengths run apart, one table)",
    )
    args = ap.parse_args(argv)
    if args.results:
        return report(_rows_of(args.results), Path(args.out), args.budgets[0])
    cfg, params = rvggt_jax.load(checkpoint.resolve(args.weights))
    size = next((hw for c, hw in PRESETS.values() if c == cfg), (cfg.img_size * 3 // 4 // 14 * 14, cfg.img_size))
    rows = []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for length in args.lengths:
        seq = scenes.sequence(args.seed, length, size, path="loop", laps=args.laps)
        budgets = sorted(set(args.budgets) | (set(args.more_budgets) if length == args.budget_length else set()))
        cells = [(p, b, False) for p in args.policies if p != "full" for b in budgets]
        cells += [("full", length, False)] if "full" in args.policies else []
        if args.bounded_capacity:
            cells += [(p, b, True) for p in args.policies if p != "full" for b in budgets]
        for policy, budget, bounded in cells:
            retrieval = RetrievalConfig(policy=policy, top_k=max(1, budget - 1))
            options = StreamOptions(retrieval=retrieval, bounded=bounded)
            capacity = args.bounded_capacity if bounded else length
            row = run_one(params, cfg, seq, options, capacity, length / args.laps)
            row.update(length=length, policy=policy, budget=budget, bounded=bounded, capacity=capacity)
            rows.append(row)
            print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
            record = {"weights": args.weights, "machine": machine(), "rows": rows}
            atomic_write(out / "results.json", json.dumps(record))
    report(rows, out, args.budgets[0])


def _rows_of(paths: list[Path]) -> list[dict]:
    """The rows of several results.json files, ordered by length; one model's only."""
    try:
        records = [json.loads(p.read_text()) for p in paths]
        weights = {r["weights"] for r in records}
        rows = [row for r in records for row in r["rows"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"error: --from: not a bench_loops results.json ({type(e).__name__}: {e})") from None
    if len(weights) != 1:
        raise SystemExit("error: --from files of different models: " + ", ".join(str(p) for p in paths))
    return sorted(rows, key=lambda row: row["length"])


def report(rows: list[dict], out: Path, budget: int) -> None:
    """table.md and the five plots of `rows` in `out`; the table printed."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "table.md", table(rows) + "\n")
    plot(rows, "ate", out / "ate_vs_length.png", f"Sim(3) ATE / spread, budget {budget}, unbounded", budget)
    plot(
        rows,
        "ate",
        out / "ate_bounded_vs_length.png",
        f"Sim(3) ATE / spread, budget {budget}, 64 slots",
        budget,
        "bounded",
    )
    plot(rows, "abs_rel", out / "absrel_vs_length.png", f"depth AbsRel, budget {budget}", budget)
    plot(rows, "state_mib", out / "memory_vs_length.png", f"state MiB, budget {budget}", budget, "both")
    plot(rows, "ms_per_frame", out / "ms_vs_length.png", f"ms a frame, budget {budget}", budget, "both")
    print(table(rows))


if __name__ == "__main__":
    main()
