"""Optical flow estimators against exact flow, on real frames, and their cost.

    python benchmarks/bench_flow.py [--estimators dis gmflow:FILE ...] [--scenes room cube] [--seed 5]
                                    [--pairs 8] [--json OUT]

- synthetic: for each scene (rendered at 128x224, 24 frames, the seed given), end-point error against
  the scene's exact flow on the pixels visible in the target frame, split into static and moving
  pixels (the scene's motion mask), at gaps 1 and 8 (``--pairs`` pairs per gap, evenly spaced):
  median, mean, and the share of pixels more than 1 px and 3 px off.
- real: lady-running frames 10 -> 11 and 10 -> 18 at 448x252 (no ground truth): the forward-backward
  error |v_ij(x) + v_ji(x + v_ij(x))| (median, share under 1 px).
- cost: seconds per pair (both directions) on this machine at 128x224 and 256x448, median of 3.

GMFlow runs at each of ``--gmflow-sizes`` (the short side frames are upsampled to; default 256 and 384).
Each learned estimator also gets a row refined by DIS (``+ dis``, as ``--flow-refine dis`` does in a run;
``--no-refined`` leaves those rows out).

GMFlow's weights default to ../shared/models/gmflow-with-refine.pkl beside the checkout when present.
Prints JSON, then a Markdown table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from dynadepth.io.images import to_uint8
from dynadepth.prepare.flow import DISRefiner, sample
from dynadepth.prepare.flow_estimators import make_estimator, refinement
from dynadepth.runtime import describe_machine, machine_info, set_threads
from dynadepth.synthetic import make_scene

SHARED = Path(__file__).resolve().parents[2] / "shared"
GMFLOW = SHARED / "models" / "gmflow-with-refine.pkl"


class Memo:
    """A learned estimator whose flows are kept by the frames' content, so that its refined row (Refined)
    does not run the network again; ``reuse`` off (the cost rows) runs it every time."""

    batch, side_by_side = 1, False

    def __init__(self, estimator) -> None:
        self.estimator, self.reuse, self.seen = estimator, True, {}

    def both(self, firsts: list[np.ndarray], seconds: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        a, b = firsts[0], seconds[0]
        key = hashlib.blake2b(a.tobytes() + b.tobytes(), digest_size=16).digest()
        if not self.reuse or key not in self.seen:
            self.seen[key] = both(self.estimator, a, b)
        return [self.seen[key]]


class Refined:
    """A learned estimator's flow (both directions) refined by DIS, as ``--flow-refine dis`` does in a run."""

    batch, side_by_side = 1, False

    def __init__(self, estimator: Memo) -> None:
        self.estimator, self.refine = estimator, DISRefiner()

    def both(self, firsts: list[np.ndarray], seconds: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        a, b = firsts[0], seconds[0]
        forward, backward = both(self.estimator, a, b)
        return [(self.refine(a, b, forward), self.refine(b, a, backward))]


def both(estimator, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return estimator.both([a], [b])[0]


def errors(flow: np.ndarray, truth: np.ndarray, keep: np.ndarray) -> dict:
    e = np.linalg.norm(flow - truth, axis=-1)[keep]
    if e.size == 0:
        return {}
    return {"median": float(np.median(e)), "mean": float(e.mean()), "over_1px": float((e > 1).mean()),
            "over_3px": float((e > 3).mean()), "pixels": int(e.size)}


def fb_error(forward: np.ndarray, backward: np.ndarray) -> np.ndarray:
    h, w = forward.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    tx, ty = xs + forward[..., 0], ys + forward[..., 1]
    inside = (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    return np.linalg.norm(forward + sample(backward, tx, ty), axis=-1)[inside]


def synthetic(estimators: dict, scenes: list[str], seed: int, pairs: int) -> list[dict]:
    rows = []
    for name in scenes:
        scene = make_scene(name, frames=24, height=128, width=224, seed=seed)
        frames = [to_uint8(scene.render_rgb(i)) for i in range(scene.frames)]
        for gap in (1, 8):
            starts = np.linspace(0, scene.frames - 1 - gap, pairs).round().astype(int)
            truth = [(i, *scene.flow(i, i + gap), scene.dynamic_mask(i)) for i in starts]
            for label, estimator in estimators.items():
                flows = [both(estimator, frames[i], frames[i + gap])[0] for i, *_ in truth]
                gt = np.concatenate([t[1][None] for t in truth])
                est = np.concatenate([f[None] for f in flows])
                visible = np.concatenate([t[2][None] for t in truth])
                moving = np.concatenate([t[3][None] for t in truth])
                rows.append({"scene": name, "seed": seed, "gap": gap, "estimator": label,
                             "static": errors(est, gt, visible & ~moving),
                             "moving": errors(est, gt, visible & moving)})
                logging.info("synthetic %s gap %d %s: %s", name, gap, label, rows[-1])
    return rows


def real(estimators: dict) -> list[dict]:
    folder = SHARED / "data" / "lady-running"
    if not folder.is_dir():
        logging.warning("%s not found: real-frame rows skipped", folder)
        return []
    read = [np.ascontiguousarray(cv2.resize(cv2.imread(str(folder / f"{i:05d}.jpg"))[..., ::-1], (448, 252),
                                            interpolation=cv2.INTER_AREA)) for i in (10, 11, 18)]
    rows = []
    for (a, b), gap in (((0, 1), 1), ((0, 2), 8)):
        for label, estimator in estimators.items():
            forward, backward = both(estimator, np.ascontiguousarray(read[a]), np.ascontiguousarray(read[b]))
            e = fb_error(forward, backward)
            rows.append({"clip": "lady-running 10->" + ("11" if gap == 1 else "18"), "gap": gap, "estimator": label,
                         "fb_median": float(np.median(e)), "fb_under_1px": float((e < 1).mean())})
    return rows


def cost(estimators: dict) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for h, w in ((128, 224), (256, 448)):
        a = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (5, 5), 1.5)
        b = np.roll(a, 3, axis=1)
        for label, estimator in estimators.items():
            if isinstance(estimator, Memo):
                estimator.reuse = False  # the network's time (and the refinement's) every time
            both(estimator, a, b)  # warm-up
            times = []
            for _ in range(3):
                t = time.perf_counter()
                both(estimator, a, b)
                times.append(time.perf_counter() - t)
            rows.append({"size": f"{h}x{w}", "estimator": label, "seconds_per_pair": float(np.median(times))})
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--estimators", nargs="+",
                        default=["dis"] + ([f"gmflow:{GMFLOW}"] if GMFLOW.is_file() else []))
    parser.add_argument("--gmflow-sizes", nargs="+", type=int, default=[256, 384],
                        help="short sides GMFlow runs at (each is a row)")
    parser.add_argument("--scenes", nargs="+", default=["room", "cube"])
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--threads", type=int)
    parser.add_argument("--device", default="cpu", help="where learned flow runs (cpu, cuda)")
    parser.add_argument("--skip", nargs="*", default=[], choices=["synthetic", "real", "cost"])
    parser.add_argument("--no-refined", dest="refined", action="store_false",
                        help="leave out the rows of learned flows refined by DIS")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    set_threads(args.threads)
    estimators = {}
    for spec in args.estimators:
        name = spec.partition(":")[0]
        for size in args.gmflow_sizes if name == "gmflow" else [None]:
            label = name if size is None else f"{name} @{size}"
            estimators[label] = make_estimator(spec, args.device, size)
            if args.refined and refinement(spec) == "dis":
                estimators[label] = Memo(estimators[label])
                estimators[f"{label} + dis"] = Refined(estimators[label])
    result = {"benchmark": "flow", "machine": machine_info(args.device),
              "synthetic": [] if "synthetic" in args.skip else synthetic(estimators, args.scenes, args.seed,
                                                                          args.pairs),
              "real": [] if "real" in args.skip else real(estimators),
              "cost": [] if "cost" in args.skip else cost(estimators)}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)
    print(f"\nflow estimators on {describe_machine(result['machine'])}\n")
    print("| scene | gap | estimator | static median / >1 px | moving median / mean / >1 px / >3 px |")
    print("|---|---|---|---|---|")
    for r in result["synthetic"]:
        s, m = r["static"], r["moving"]
        print(f"| {r['scene']} (seed {r['seed']}) | {r['gap']} | {r['estimator']} | {s['median']:.3f} / "
              f"{s['over_1px']:.1%} | {m['median']:.3f} / {m['mean']:.2f} / {m['over_1px']:.1%} / "
              f"{m['over_3px']:.1%} |")
    if result["real"]:
        print("\n| real frames | estimator | forward-backward median | under 1 px |\n|---|---|---|---|")
        for r in result["real"]:
            print(f"| {r['clip']} | {r['estimator']} | {r['fb_median']:.3f} px | {r['fb_under_1px']:.1%} |")
    print("\n| size | estimator | s per pair (both directions) |\n|---|---|---|")
    for r in result["cost"]:
        print(f"| {r['size']} | {r['estimator']} | {r['seconds_per_pair']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
