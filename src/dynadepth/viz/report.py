"""WS/report.html: one self-contained page per workspace that opens from disk with no server.

It links (relative paths) the videos and pictures of :mod:`dynadepth.viz.outputs`, draws the loss
curves as inline SVG (log scale, one line per term), and lists the metrics (WS/metrics.json, when
the input had ground truth) and the run's settings (WS/stages.json). No scripts, no external files.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

from dynadepth.io.atomic import atomic_write_bytes

COLOURS = {"total": "#222222", "flow_2d": "#1f77b4", "disparity": "#2ca02c", "prior": "#d62728", "static": "#9467bd"}


def loss_svg(history: list[dict], width: int = 640, height: int = 260) -> str:
    """An inline SVG chart of each loss term against the step (log10 y axis)."""
    if not history:
        return "<p>No loss curves (the workspace was not trained).</p>"
    terms = [k for k in COLOURS if any(r.get(k, 0) > 0 for r in history)]
    values = [math.log10(r[k]) for r in history for k in terms if r.get(k, 0) > 0]
    low, high = min(values), max(values)
    high = high if high > low else low + 1
    steps = [r["step"] for r in history]
    left, bottom = 50, 30

    def x(step):
        return left + (step - steps[0]) / max(steps[-1] - steps[0], 1) * (width - left - 10)

    def y(value):
        return 10 + (high - math.log10(value)) / (high - low) * (height - bottom - 10)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
             'aria-label="loss curves">', f'<rect width="{width}" height="{height}" fill="white"/>']
    for decade in range(math.floor(low), math.ceil(high) + 1):
        if low <= decade <= high:
            parts.append(f'<line x1="{left}" x2="{width - 10}" y1="{y(10 ** decade):.1f}" y2="{y(10 ** decade):.1f}" '
                         'stroke="#ddd"/>')
            parts.append(f'<text x="4" y="{y(10 ** decade) + 4:.1f}" font-size="11">1e{decade}</text>')
    for k, term in enumerate(terms):
        points = " ".join(f"{x(r['step']):.1f},{y(r[term]):.1f}" for r in history if r.get(term, 0) > 0)
        parts.append(f'<polyline fill="none" stroke="{COLOURS[term]}" stroke-width="1.2" points="{points}"/>')
        parts.append(f'<text x="{left + 10 + 90 * k}" y="{height - 8}" font-size="12" fill="{COLOURS[term]}">'
                     f'{term}</text>')
    warmup = [r["step"] for r in history if r.get("phase") == "warmup"]
    if warmup:
        parts.append(f'<line x1="{x(warmup[-1]):.1f}" x2="{x(warmup[-1]):.1f}" y1="10" y2="{height - bottom}" '
                     'stroke="#999" stroke-dasharray="4 3"/>')
    parts.append("</svg>")
    return "".join(parts)


def _runtime_section(runtime: dict) -> str:
    """Where the training ran and in which precision (WS/runtime.json), or nothing for an older workspace."""
    if not runtime:
        return ""
    from dynadepth.runtime import Precision, describe_machine

    precision = Precision(**runtime["precision"]).describe()
    return (f"<h2>Machine and precision</h2><p>{html.escape(describe_machine(runtime['machine']))}</p>"
            f"<p>{html.escape(precision)}</p>")


def _metrics_table(metrics: dict) -> str:
    rows = []
    for stage in ("init", "final"):
        if stage not in metrics:
            continue
        for region in ("full", "dynamic", "static"):
            m = metrics[stage].get(region, {})
            if m.get("l1_rel") is None:
                continue
            rows.append(f"<tr><td>{'prior' if stage == 'init' else 'ours'}</td><td>{region}</td>"
                        + "".join(f"<td>{m[k]:.4f}</td>" for k in ("l1_rel", "log_rmse", "rmse", "delta1")) + "</tr>")
    if not rows:
        return "<p>No ground truth for this workspace.</p>"
    return ("<table><tr><th>depth</th><th>region</th><th>L1 rel</th><th>log RMSE</th><th>RMSE</th>"
            "<th>&delta;&lt;1.25</th></tr>" + "".join(rows) + "</table>")


def write_report(ws: str | Path, outputs: dict[str, Path]) -> Path:
    ws = Path(ws)

    def rel(path: Path) -> str:
        return html.escape(path.relative_to(ws).as_posix())

    def video(name: str, caption: str) -> str:
        if name not in outputs:
            return ""
        return (f'<figure><video src="{rel(outputs[name])}" controls loop muted preload="auto"></video>'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    history = json.loads((ws / "loss_curves.json").read_text()) if (ws / "loss_curves.json").is_file() else []
    metrics = json.loads((ws / "metrics.json").read_text()) if (ws / "metrics.json").is_file() else {}
    stages = json.loads((ws / "stages.json").read_text()) if (ws / "stages.json").is_file() else {}
    settings = {name: entry.get("settings") for name, entry in stages.items()}
    runtime = json.loads((ws / "runtime.json").read_text()) if (ws / "runtime.json").is_file() else {}
    seconds = {name: entry.get("seconds") for name, entry in stages.items() if entry.get("seconds") is not None}
    xt = outputs.get("xt")
    body = [
        f"<h1>dynadepth: {html.escape(ws.name)}</h1>",
        "<h2>Input and depth</h2>",
        video("input", "input frames"), video("side_by_side", "input | prior | ours (one colour range)"),
        video("depth", "our depth (turbo: red near, blue far)"), video("disparity", "our disparity (white near)"),
        "<h2>x-t slice</h2>",
        (f'<figure><img src="{rel(xt)}" alt="x-t slice"><figcaption>one image row over time (top to bottom): '
         "input | prior | ours; zigzags are flicker</figcaption></figure>") if xt else "",
        "<h2>Re-projected into a reference frame</h2>",
        video("reprojected", "every frame moved with our depth into the middle frame's camera; the static "
              "scene should stand still"),
        "<h2>Scene flow</h2>",
        video("scene_flow", "optical flow | scene flow from the prior | our scene flow (projected; hue = direction, "
              "saturation = magnitude, white = still)"),
        "<h2>Loss curves</h2>", loss_svg(history),
        "<h2>Metrics</h2>", _metrics_table(metrics),
        "<h2>Run settings</h2>",
        f"<pre>{html.escape(json.dumps({'stages': settings, 'stage_seconds': seconds}, indent=2, default=str))}</pre>",
        _runtime_section(runtime),
    ]
    page = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>dynadepth report</title><style>"
            "body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}video,img{max-width:100%}"
            "figure{margin:1em 0}td,th{padding:2px 8px;text-align:right}pre{background:#f6f6f6;padding:8px;"
            "overflow:auto;font-size:12px}</style></head><body>" + "\n".join(b for b in body if b) + "</body></html>")
    path = ws / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
