"""`dynadepth eval`'s tables: means over sequences, table.md and table.csv from results.json."""

from __future__ import annotations

import csv
import logging
import math
import os
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_write_bytes, atomic_write_json
from dynadepth.io.sintel import EXACT_SCENE_FLOW_GAPS
from dynadepth.metrics.errors import REGIONS

log = logging.getLogger(__name__)


METRICS = ("l1_rel", "log_rmse", "rmse", "delta1", "temporal")


LABELS = {"l1_rel": "L1 rel", "log_rmse": "log RMSE", "rmse": "RMSE", "delta1": "δ<1.25", "temporal": "temporal"}


def mean_over_sequences(sequences: dict) -> dict:
    """Each metric's mean over the sequences that have it (every sequence weighs the same)."""
    ok = [m for m in sequences.values() if "error" not in m]
    mean: dict = {}
    for region in REGIONS:
        mean[region] = {}
        for metric in METRICS:
            values = [m[region][metric] for m in ok if m.get(region, {}).get(metric) is not None]
            mean[region][metric] = float(np.mean(values)) if values else None
    return mean


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:.4f}" if abs(value) < 10 else f"{value:.3f}"


NOT_RUN = {"pending": True}
"""A (sequence, method) with no result yet: a table written while the runs go on says so."""


def _row(metrics: dict) -> list[str]:
    if metrics.get("pending"):
        return ["not run yet"] + [""] * (len(REGIONS) * len(METRICS) - 1)
    if "error" in metrics:
        return [f"failed: {metrics['error'][:60]}"] + [""] * (len(REGIONS) * len(METRICS) - 1)
    return [_fmt(metrics.get(r, {}).get(m)) for r in REGIONS for m in METRICS]


SCENE_FLOW_GAPS = tuple(f"gap_{k}" for k in EXACT_SCENE_FLOW_GAPS)


def _scene_flow_table(methods: dict, sequences: list[str]) -> list[str]:
    """table.md's scene-flow section: each run's 3D end-point error against the exact scene flow (static
    pixels, and moving pixels in scene units and relative to the true motion), where it was scored."""
    rows = [[seq, name, *[_fmt(m["scene_flow"].get(g, {}).get(k)) for g in SCENE_FLOW_GAPS
                          for k in ("static", "moving", "moving_relative")]]
            for seq in sequences for name, v in methods.items()
            if (m := v["sequences"].get(seq, {})).get("scene_flow")]
    if not rows:
        return []
    header = ["sequence", "method"] + [f"{g.replace('_', ' ')} {k}" for g in SCENE_FLOW_GAPS
                                       for k in ("static", "moving", "moving / true motion")]
    return ["## Scene flow", "", "3D end-point error of S_{i->i+k} against the exact scene flow, in scene units "
            "(static: |S| on static pixels; moving: |S - S_true| on moving pixels, and that over the mean true "
            "motion: 1 = as large as the motion, what zero scene flow scores).", "",
            "| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(r) + " |" for r in rows] + [""]


FIELD_COLUMNS = (
    ("SSI Abs Rel Full", lambda m: m.get("field", {}).get("ssi", {}).get("full", {}).get("abs_rel")),
    ("SSI Abs Rel Dynamic", lambda m: m.get("field", {}).get("ssi", {}).get("dynamic", {}).get("abs_rel")),
    ("SSI Abs Rel Static", lambda m: m.get("field", {}).get("ssi", {}).get("static", {}).get("abs_rel")),
    ("SSI δ<1.25", lambda m: m.get("field", {}).get("ssi", {}).get("full", {}).get("delta1")),
    ("TAE", lambda m: m.get("field", {}).get("tae")),
    ("EPE3D", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("epe3d")),
    ("Acc3DS", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("acc3d_strict")),
    ("Acc3DR", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("acc3d_relaxed")),
    ("Outliers3D", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("outliers3d")),
    ("ATE / path", lambda m: m.get("field", {}).get("cameras", {}).get("ate_fraction_of_path")),
    ("RPE t", lambda m: m.get("field", {}).get("cameras", {}).get("rpe_translation_rmse")),
    ("RPE r (deg)", lambda m: m.get("field", {}).get("cameras", {}).get("rpe_rotation_deg_rmse")),
    ("masks P", lambda m: m.get("field", {}).get("masks", {}).get("precision")),
    ("masks R", lambda m: m.get("field", {}).get("masks", {}).get("recall")),
)


"""table.md's columns of the literature's metrics: (header, the value of one sequence's result)."""


def _field_table(methods: dict, sequences: list[str]) -> list[str]:
    """table.md's section of the literature's metrics: each method's mean over the sequences, then each sequence."""
    header = ["sequence", "method"] + [name for name, _ in FIELD_COLUMNS]
    rows = []
    for seq in ["mean", *sequences]:
        for name, v in methods.items():
            scored = [m for m in v["sequences"].values() if "error" not in m]
            if seq == "mean":
                cells = []
                for _, get in FIELD_COLUMNS:
                    values = [get(m) for m in scored if get(m) is not None]
                    cells.append(_fmt(float(np.mean(values)) if values else None))
            else:
                metrics = v["sequences"].get(seq, {})
                if "error" in metrics or not metrics:
                    continue
                cells = [_fmt(get(metrics)) for _, get in FIELD_COLUMNS]
            rows.append([seq, name, *cells])
    return ["## The field's metrics", "", "Depth after one scale and shift in disparity per sequence (SSI: Abs Rel, "
            "δ<1.25); TAE: Abs Rel of each frame's depth moved into the next along the exact cameras and flow, both "
            "ways, static pixels; scene flow S_{i->i+1} on moving pixels, in scene units (EPE3D; Acc3DS: error < 0.05 "
            "or < 5%; Acc3DR: < 0.1 or < 10%; Outliers3D: > 0.3 or > 10%); cameras after a Sim(3) alignment (ATE as "
            "a share of the path, RPE between neighbouring frames); the motion masks the cameras used against the "
            "truth's (P: the share of pixels marked moving that move; R: the share of moving pixels marked).", "",
            "| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(r) + " |" for r in rows] + [""]


def write_tables(results: dict, out: Path) -> None:
    """OUT/table.md (the mean, then each sequence), OUT/table.csv (one row per sequence|mean and method),
    OUT/results.json."""
    settings = results["settings"]
    methods = results["methods"]
    for method in methods.values():
        method["sequences"] = {s: method["sequences"][s] for s in settings["sequences"] if s in method["sequences"]}
        method["mean"] = mean_over_sequences(method["sequences"])
        method["scored"] = sum("error" not in m for m in method["sequences"].values())
    header = ["method"] + [f"{r.capitalize()} {LABELS[m]}" for r in REGIONS for m in METRICS]
    lines = [f"# Depth accuracy ({len(settings['sequences'])} sequences)", "",
             f"Input flow: **{settings['flow']}** "
             f"({'exact, from the data' if settings['flow'] == 'gt' else 'estimated by the flow stage'}); "
             f"cameras: **{settings['cameras']}**; "
             f"preset: **{settings['preset']}** {' '.join(settings['overrides'])}; "
             f"one scale per sequence: **{settings['scale'] if settings['cameras'] == 'gt' else 'median'}**; "
             "ground truth beyond 80 m excluded; Dynamic/Static from the motion masks. Lower is better except "
             "δ<1.25. Temporal: mean |change of log depth along the ground-truth flow − true change| (README).", ""]

    def table(rows: list[list[str]]) -> list[str]:
        return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
               ["| " + " | ".join(r) + " |" for r in rows] + [""]

    count = {m: v["scored"] for m, v in methods.items()}
    total = len(settings["sequences"])
    lines += ["## Mean over sequences", ""]
    lines += table([[name + ("" if count[name] == total else f" ({count[name]} of {total})"), *_row(v["mean"])]
                    for name, v in methods.items()])
    for seq in settings["sequences"]:
        lines += [f"## {seq}", ""]
        lines += table([[name, *_row(v["sequences"].get(seq, NOT_RUN))] for name, v in methods.items()])
    lines += _scene_flow_table(methods, settings["sequences"])
    lines += _field_table(methods, settings["sequences"])
    atomic_write_bytes(out / "table.md", "\n".join(lines).encode())
    rows = []
    for name, v in methods.items():
        for seq, metrics in [("mean", v["mean"]), *list(v["sequences"].items())]:
            row = {"sequence": seq, "method": name, "error": metrics.get("error", "")}
            for r in REGIONS:
                for m in METRICS:
                    row[f"{r}_{m}"] = "" if "error" in metrics else metrics.get(r, {}).get(m)
            for gap in SCENE_FLOW_GAPS:
                for key in ("static", "moving", "moving_relative"):
                    row[f"scene_flow_{gap}_{key}"] = metrics.get("scene_flow", {}).get(gap, {}).get(key, "")
            for label, get in FIELD_COLUMNS:
                value = None if seq == "mean" or "error" in metrics else get(metrics)
                row[label.lower().replace(" ", "_").replace("<", "lt").replace("(", "").replace(")", "")] = \
                    "" if value is None else value
            rows.append(row)
    with open(out / "table.csv.tmp", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else ["sequence", "method"])
        writer.writeheader()
        writer.writerows(rows)
    os.replace(out / "table.csv.tmp", out / "table.csv")
    atomic_write_json(out / "results.json", results)
