"""WS/report.html: one self-contained page per workspace that opens from disk with no server.

It opens with a summary (input, frames and size, time per stage, cameras registered, precision and
device, the headline metrics when the input had ground truth), then still frames (input | prior | ours),
a top-down plot of the camera path with registered and interpolated frames marked, a per-frame plot of
the static scene's consistency (prior vs ours), the videos and pictures of :mod:`dynadepth.viz.outputs`
(relative links), the loss curves, the metrics and the run's settings. Charts are inline SVG; no
scripts, no external files.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_write_bytes
from dynadepth.optimize.objective import TERMS
from dynadepth.prepare import camera_motion
from dynadepth.prepare.workspace import WorkspaceLayout
from dynadepth.runtime import Precision, describe_machine

COLOURS = {"total": "#222222", "flow_2d": "#1f77b4", "disparity": "#2ca02c", "prior": "#d62728", "static": "#9467bd",
           "anchor": "#8c564b", "ours": "#1f77b4"}
REGISTERED, INTERPOLATED = "#1f77b4", "#ff7f0e"


def _read(path: Path, default):
    return json.loads(path.read_text()) if path.is_file() else default


def nice_ticks(low: float, high: float, count: int = 5) -> list[float]:
    """Round tick values (1, 2 or 5 times a power of ten apart) covering [low, high]."""
    raw = (high - low) / max(count - 1, 1)
    power = 10 ** math.floor(math.log10(raw)) if raw > 0 else 1.0
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first = math.ceil(low / step - 1e-9) * step
    return [round(first + k * step, 12) for k in range(int((high - first) / step + 1e-9) + 1)]


def line_chart(series: dict[str, list[tuple[float, float | None]]], xlabel: str, ylabel: str, label: str,
               log_y: bool = False, width: int = 640, height: int = 260, marker_x: float | None = None) -> str:
    """An inline SVG chart, one polyline a series ({name: [(x, y), ...]}, coloured by COLOURS), with
    labelled axes and ticks; ``log_y`` draws log10(y) (points with y <= 0 are left out)."""
    def keep(y: float) -> bool:
        return math.isfinite(y) and (y > 0 or not log_y)

    pts = {k: [(x, math.log10(y) if log_y else y) for x, y in v if y is not None and keep(y)]
           for k, v in series.items()}
    pts = {k: v for k, v in pts.items() if v}
    if not pts:
        return ""
    xs = [x for v in pts.values() for x, _ in v]
    ys = [y for v in pts.values() for _, y in v]
    x0, x1 = min(xs), max(xs)
    y0, y1 = (min(ys), max(ys)) if log_y else (min(0.0, min(ys)), max(ys))
    x1, y1 = (x1 if x1 > x0 else x0 + 1), (y1 if y1 > y0 else y0 + 1)
    left, right, top, bottom = 62, 12, 10, 46

    def px(x):
        return left + (x - x0) / (x1 - x0) * (width - left - right)

    def py(y):
        return top + (y1 - y) / (y1 - y0) * (height - top - bottom)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
             f'aria-label="{html.escape(label)}">', f'<rect width="{width}" height="{height}" fill="white"/>']
    ticks = range(math.floor(y0), math.ceil(y1) + 1) if log_y else nice_ticks(y0, y1)
    for t in ticks:
        if y0 - 1e-9 <= t <= y1 + 1e-9:
            text = f"1e{t}" if log_y else f"{t:g}"
            parts.append(f'<line x1="{left}" x2="{width - right}" y1="{py(t):.1f}" y2="{py(t):.1f}" stroke="#ddd"/>'
                         f'<text x="{left - 4}" y="{py(t) + 4:.1f}" font-size="11" text-anchor="end">{text}</text>')
    for t in nice_ticks(x0, x1):
        parts.append(f'<text x="{px(t):.1f}" y="{height - bottom + 14}" font-size="11" text-anchor="middle">'
                     f"{t:g}</text>")
    parts.append(f'<text x="{(left + width - right) / 2:.0f}" y="{height - 18}" font-size="12" '
                 f'text-anchor="middle">{html.escape(xlabel)}</text>')
    parts.append(f'<text x="12" y="{(top + height - bottom) / 2:.0f}" font-size="12" text-anchor="middle" '
                 f'transform="rotate(-90 12 {(top + height - bottom) / 2:.0f})">{html.escape(ylabel)}</text>')
    for k, (name, v) in enumerate(pts.items()):
        points = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in v)
        widths = {"prior": 2.6}  # drawn under ours, wider, so that both show where they agree
        parts.append(f'<polyline fill="none" stroke="{COLOURS.get(name, "#555")}" '
                     f'stroke-width="{widths.get(name, 1.4)}" points="{points}"/>')
        parts.append(f'<text x="{left + 10 + 90 * k}" y="{height - 4}" font-size="12" '
                     f'fill="{COLOURS.get(name, "#555")}">{html.escape(name)}</text>')
    if marker_x is not None:
        parts.append(f'<line x1="{px(marker_x):.1f}" x2="{px(marker_x):.1f}" y1="{top}" y2="{height - bottom}" '
                     'stroke="#999" stroke-dasharray="4 3"/>')
    parts.append("</svg>")
    return "".join(parts)


def loss_svg(history: list[dict], width: int = 640, height: int = 260) -> str:
    """Each loss term against the step (log10 y axis); a dashed line ends the warm-up."""
    if not history:
        return "<p>No loss curves (the workspace was not trained).</p>"
    terms = [k for k in TERMS if any(r.get(k, 0) > 0 for r in history)]  # the trainer's terms, all of them
    warmup = [r["step"] for r in history if r.get("phase") == "warmup"]
    return line_chart({t: [(r["step"], r.get(t, 0)) for r in history] for t in terms}, "optimisation step",
                      "loss (log scale)", "loss curves", log_y=True, width=width, height=height,
                      marker_x=warmup[-1] if warmup else None)


def consistency_svg(per_frame: dict) -> str:
    """Median disagreement of the static scene between frames i and i + 1, prior vs ours, per frame."""
    if not per_frame or not per_frame.get("ours"):
        return ""
    chart = line_chart({k: [(i, 100 * v if v is not None else None) for i, v in enumerate(per_frame.get(k, []))]
                        for k in ("prior", "ours")}, "frame i (pair i, i + 1)", "static disagreement (%)",
                       "static consistency")
    rough = per_frame.get("roughness") or {}
    noise = "" if rough.get("ours") is None else (
        f" Spatial noise of log depth where the image is flat (static pixels; lower is smoother): ours "
        f"{rough['ours']:.4f}" + ("" if rough.get("prior") is None else f", the prior {rough['prior']:.4f}") + ".")
    coarse = (per_frame.get("roughness_blocks") or {}).get("8") or {}
    noise += "" if coarse.get("ours") is None else (
        f" On blocks of 8 pixels (blotches): ours {coarse['ours']:.4f}"
        + ("" if coarse.get("prior") is None else f", the prior {coarse['prior']:.4f}") + ".")
    tae = per_frame.get("tae") or {}
    noise += "" if tae.get("ours") is None else (
        f" Temporal alignment error (the static scene moved along the flow both ways, mean relative disagreement): "
        f"ours {tae['ours']:.4f}" + ("" if tae.get("prior") is None else f", the prior {tae['prior']:.4f}") + ".")
    return chart and (chart + "<p>Median relative depth disagreement of static pixels moved along the flow into the "
                      "next camera (lower is more consistent; a flickering prior is high)." + noise + "</p>")


def camera_path_svg(cameras: dict, width: int = 420, height: int = 320) -> str:
    """Camera centres seen from above (along the cameras' mean down direction), registered frames filled,
    interpolated ones hollow, with a short tick for each camera's viewing direction."""
    frames = cameras.get("frames", [])
    if len(frames) < 2:
        return ""
    poses = np.array([f["world_from_cam"] for f in frames], float)
    centres, right, forward = poses[:, :3, 3], poses[:, :3, 0].mean(0), poses[:, :3, 2].mean(0)
    down = np.cross(forward, right)
    if np.linalg.norm(down) < 1e-9:
        return ""
    down /= np.linalg.norm(down)
    right = right - down * (right @ down)
    right /= np.linalg.norm(right)
    ahead = np.cross(right, down)  # completes a right-handed top-down view: x right, y ahead
    u, v = centres @ right, centres @ ahead
    du, dv = poses[:, :3, 2] @ right, poses[:, :3, 2] @ ahead
    span = max(np.ptp(u), np.ptp(v), 1e-9)
    margin = 30
    scale = (min(width, height) - 2 * margin) / span

    def sx(a):
        return width / 2 + (a - (u.max() + u.min()) / 2) * scale

    def sy(b):
        return height / 2 - (b - (v.max() + v.min()) / 2) * scale

    tick = 0.06 * span
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
             'aria-label="camera path">', f'<rect width="{width}" height="{height}" fill="white" stroke="#ddd"/>',
             '<polyline fill="none" stroke="#bbb" points="'
             + " ".join(f"{sx(a):.1f},{sy(b):.1f}" for a, b in zip(u, v, strict=True)) + '"/>']
    for i, frame in enumerate(frames):
        registered = frame.get("registered", True)
        colour = REGISTERED if registered else INTERPOLATED
        parts.append(f'<line x1="{sx(u[i]):.1f}" y1="{sy(v[i]):.1f}" x2="{sx(u[i] + tick * du[i]):.1f}" '
                     f'y2="{sy(v[i] + tick * dv[i]):.1f}" stroke="{colour}"/>')
        parts.append(f'<circle class="{"registered" if registered else "interpolated"}" cx="{sx(u[i]):.1f}" '
                     f'cy="{sy(v[i]):.1f}" r="3.5" fill="{colour if registered else "white"}" stroke="{colour}">'
                     f'<title>{html.escape(frame["name"])}</title></circle>')
    parts.append(f'<text x="{sx(u[0]) + 6:.1f}" y="{sy(v[0]) - 6:.1f}" font-size="11">first</text>')
    parts.append(f'<text x="8" y="{height - 8}" font-size="11"><tspan fill="{REGISTERED}">&#9679; registered</tspan> '
                 f'<tspan fill="{INTERPOLATED}">&#9675; interpolated</tspan> (seen from above)</text></svg>')
    return "".join(parts)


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


def summary(ws: Path) -> dict:
    """The facts the report opens with, from the workspace's files (absent ones are left out)."""
    layout = WorkspaceLayout(ws)
    stages = _read(layout.stages_file, {})
    frames = _read(layout.frames_file, {})
    cameras = _read(layout.cameras_file, {})
    runtime = _read(layout.runtime_file, {})
    metrics = _read(layout.metrics_file, {})
    out: dict = {"input": stages.get("frames", {}).get("notes", {}).get("input") or frames.get("source")}
    if frames.get("frames"):
        height, width = frames.get("size", [None, None])
        out |= {"frames": len(frames["frames"]), "size": f"{width}x{height}"}
        if frames.get("original_size") and frames["original_size"] != frames.get("size"):
            out["size"] += " (from {1}x{0})".format(*frames["original_size"])
    seconds = {name: entry["seconds"] for name, entry in stages.items() if entry.get("seconds") is not None}
    if seconds:
        out["seconds"] = seconds
    if cameras.get("frames"):
        out["registered"] = sum(bool(f.get("registered", True)) for f in cameras["frames"])
        out["cameras"] = len(cameras["frames"])
        out["camera_source"] = cameras.get("source")
    motion = _read(layout.masks_dir / camera_motion.RECORD_FILE, {})
    if motion:
        out["camera_motion"] = motion["camera_motion"]["kind"]
        out["overlay"] = motion["overlay"].get("fraction", 0.0)
    if runtime:
        out["machine"] = describe_machine(runtime["machine"])
        out["precision"] = Precision(**runtime["precision"]).describe()
    headline = {}
    for stage, who in (("init", "prior"), ("final", "ours")):
        for region in ("full", "dynamic", "static"):
            value = metrics.get(stage, {}).get(region, {}).get("l1_rel")
            if value is not None:
                headline[f"{who} {region}"] = value
    if headline:
        out["l1_rel"] = headline
    return out


def _summary_html(facts: dict) -> str:
    rows = []
    if facts.get("input"):
        rows.append(("input", html.escape(str(facts["input"]))))
    if "frames" in facts:
        rows.append(("frames", f"{facts['frames']} at {facts['size']}"))
    if "cameras" in facts:
        rows.append(("cameras", f"{facts['registered']} of {facts['cameras']} registered"
                     + (f" ({html.escape(str(facts['camera_source']))})" if facts.get("camera_source") else "")
                     + ("" if facts["registered"] == facts["cameras"] else
                        f"; {facts['cameras'] - facts['registered']} interpolated")))
    if "camera_motion" in facts:
        rows.append(("camera motion", f"{html.escape(facts['camera_motion'])}; burnt-in overlay "
                     f"{100 * facts['overlay']:.2f}% of the frame"))
    if "seconds" in facts:
        total = sum(facts["seconds"].values())
        rows.append(("time", f"{total:.0f} s: " + ", ".join(f"{k} {v:.1f} s" for k, v in facts["seconds"].items())))
    if "machine" in facts:
        rows.append(("device", html.escape(facts["machine"])))
        rows.append(("precision", html.escape(facts["precision"])))
    if "l1_rel" in facts:
        rows.append(("depth L1 rel", ", ".join(f"{k} {v:.4f}" for k, v in facts["l1_rel"].items())))
    body = "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows)
    return f'<table class="summary">{body}</table>'


def write_report(ws: str | Path, outputs: dict[str, Path]) -> Path:
    ws = Path(ws)

    def rel(path: Path) -> str:
        return html.escape(path.relative_to(ws).as_posix())

    def video(name: str, caption: str) -> str:
        if name not in outputs:
            return ""
        return (f'<figure><video src="{rel(outputs[name])}" controls loop muted preload="auto"></video>'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    layout = WorkspaceLayout(ws)
    history = _read(layout.loss_curves_file, [])
    metrics = _read(layout.metrics_file, {})
    stages = _read(layout.stages_file, {})
    settings = {name: entry.get("settings") for name, entry in stages.items()}
    per_frame = _read(outputs["consistency"], {}) if "consistency" in outputs else {}
    stills = [outputs[k] for k in sorted(outputs) if k.startswith("still_")]
    xt = outputs.get("xt")
    body = [
        f"<h1>dynadepth: {html.escape(ws.name)}</h1>",
        _summary_html(summary(ws)),
        "<h2>Frames: input | prior | ours</h2>" if stills else "",
        "".join(f'<figure class="still"><img src="{rel(p)}" alt="{html.escape(p.stem)}"><figcaption>'
                f"{html.escape(p.stem)}: input | prior | ours (turbo: red near, blue far)</figcaption></figure>"
                for p in stills),
        "<h2>Cameras and consistency</h2><div class='row'>",
        camera_path_svg(_read(layout.cameras_file, {})), consistency_svg(per_frame), "</div>",
        "<h2>Videos</h2>",
        video("side_by_side", "input | prior | ours (one colour range)"), video("input", "input frames"),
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
        f"<pre>{html.escape(json.dumps({'stages': settings}, indent=2, default=str))}</pre>",
    ]
    page = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>dynadepth report</title><style>"
            "body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}video{width:100%}img{max-width:100%}"
            "figure{margin:1em 0}.still img{width:100%;image-rendering:pixelated}"
            "td,th{padding:2px 8px;text-align:right}.summary th{text-align:left}"
            ".summary td{text-align:left}.row{display:flex;gap:16px;flex-wrap:wrap;align-items:flex-start}"
            "pre{background:#f6f6f6;padding:8px;overflow:auto;font-size:12px}</style></head><body>"
            + "\n".join(b for b in body if b) + "</body></html>")
    path = ws / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
