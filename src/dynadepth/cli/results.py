"""The command line, a finished workspace's results: `dynadepth export`, `viz`, `view` and `apps`."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from dynadepth.apps.insert import InsertedObject, write_insert
from dynadepth.apps.keyframes import read_spec
from dynadepth.apps.light import PointLight, write_light
from dynadepth.apps.segment import fit_and_save_proxies, load_proxies, write_segment
from dynadepth.export import clean_results, export, load_results
from dynadepth.io.errors import UsageError
from dynadepth.viz.outputs import write_viz
from dynadepth.viz.report import write_report
from dynadepth.viz.viewer import serve, write_recording

log = logging.getLogger("dynadepth")


def add_export(sub) -> None:
    export = sub.add_parser("export", help="write a workspace's results in other formats (into WS/out/)")
    export.add_argument("target", nargs="+", metavar="WS", help="the workspace (`export cameras WS` is the same "
                        "as `export WS` with a camera format)")
    export.add_argument("--format", required=True, action="append",
                        choices=["exr", "png16", "ply", "scene-flow", "colmap", "tum", "json"],
                        help="exr (float32 depth), png16 (16-bit depth + scale.json), ply (coloured world points per "
                        "frame), scene-flow (npz), colmap | tum | json (cameras); repeat for several")
    export.add_argument("-o", "--output", type=Path, help="where (default WS/out/, cameras WS/export/...)")
    export.add_argument("--clean-edges", action="store_true",
                        help="sharpen depth edges first (paper Sec. 5.4: each pixel of a depth-jump band takes "
                             "the depth of the nearby pixel off the band most like it in colour)")
    export.add_argument("--stride", type=int, default=1, help="ply: every n-th pixel in each direction (default 1)")


def add_viz(sub) -> None:
    viz = sub.add_parser("viz", help="depth videos, x-t slices, re-projection, scene-flow pictures and "
                         "WS/report.html for a finished workspace")
    viz.add_argument("workspace", type=Path)
    viz.add_argument("--row", type=int, help="image row of the x-t slice (default: the middle)")
    viz.add_argument("--reference", type=int, help="frame (0-based) whose camera the video is re-projected into "
                     "(default: the middle one)")


def add_view(sub) -> None:
    view = sub.add_parser("view", help="write a 4D rerun recording (WS/out/scene.rrd) of cameras, points, depth "
                          "and scene flow")
    view.add_argument("workspace", type=Path)
    view.add_argument("-o", "--output", type=Path, help="where (default WS/out/scene.rrd)")
    view.add_argument("--stride", type=int, default=2, help="every n-th pixel in the point clouds (default 2)")
    view.add_argument("--serve", action="store_true", help="then open it in rerun's web viewer")


def add_apps(sub) -> None:
    apps = sub.add_parser("apps", help="editing effects on a finished workspace: insert, light, segment (WS/out/)")
    app = apps.add_subparsers(dest="app", required=True)
    ins = app.add_parser("insert", help="insert a textured 3D object, composited by depth")
    ins.add_argument("workspace", type=Path)
    ins.add_argument("--object", default="box", help="box | sphere | a mesh file (obj, ply, stl, glb; via trimesh)")
    ins.add_argument("--size", default="0.2", help="box half-sizes x,y,z (one: a cube), sphere radius, mesh scale")
    ins.add_argument("--position", help="x,y,z in world coordinates (cameras.json's frame and units)")
    ins.add_argument("--trajectory", type=Path, help="JSON/YAML keyframes [{frame, position, rotation}, ...]")
    ins.add_argument("--color", default="0.9,0.55,0.15", help="r,g,b in [0, 1]")
    lig = app.add_parser("light", help="insert a point light that shades the scene from the depth")
    lig.add_argument("workspace", type=Path)
    lig.add_argument("--position", help="x,y,z in world coordinates")
    lig.add_argument("--trajectory", type=Path, help="JSON/YAML keyframes [{frame, position, intensity, color}, ...]")
    lig.add_argument("--color", default="1.0,0.85,0.6", help="r,g,b")
    lig.add_argument("--intensity", type=float, default=1.0, help="scaled by 1 / distance^2 (world units)")
    lig.add_argument("--ambient", type=float, default=0.6, help="the frame's own light kept (default 0.6)")
    lig.add_argument("--shadows", action="store_true", help="ray-march the depth map towards the light")
    seg = app.add_parser("segment", help="colour pixels by the 3D box / plane proxy their point falls in")
    seg.add_argument("workspace", type=Path)
    which = seg.add_mutually_exclusive_group(required=True)
    which.add_argument("--proxies", type=Path, help="JSON/YAML proxy file (README, 'Editing effects')")
    which.add_argument("--keyframe-masks", type=Path, metavar="DIR",
                       help="fit a box proxy per object from rough masks on a few keyframes: DIR/<object>/<frame>.png "
                       "(white = the object); the fitted proxies are written to the output folder's proxies.yaml")
    seg.add_argument("--margin", type=float, default=0.05,
                     help="with --keyframe-masks: grow each box across by this share of its extent per side "
                     "(default 0.05)")
    seg.add_argument("--depth-margin", type=float, default=0.1,
                     help="with --keyframe-masks: extend each box along the ray by this share of its distance "
                     "at both ends (default 0.1)")
    for parser_ in (ins, lig, seg):
        parser_.add_argument("-o", "--output", type=Path, help="folder (default WS/out/insert|light|segment)")
        parser_.add_argument("--clean-edges", action="store_true",
                             help="sharpen depth edges first (paper Sec. 5.4; as `dynadepth export --clean-edges`)")


def cmd_export(args: argparse.Namespace) -> int:
    target = list(args.target)
    if len(target) == 2 and target[0] == "cameras":
        target = target[1:]
        if any(f not in ("colmap", "tum", "json") for f in args.format):
            raise UsageError("export cameras: --format colmap, tum or json")
    if len(target) != 1:
        raise UsageError(f"export: give one workspace, got {' '.join(args.target)}")
    for fmt in args.format:
        out = export(Path(target[0]), fmt, args.output, clean_edges=args.clean_edges, stride=args.stride)
        print(f"wrote {out} ({fmt})")
    return 0


def _vector(text: str, name: str, count: int | None = 3) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise UsageError(f"--{name} {text}: expected comma-separated numbers") from None
    if count is not None and len(values) != count:
        raise UsageError(f"--{name} {text}: expected {count} numbers")
    return values


def _keyframes(args: argparse.Namespace) -> list[dict]:
    if args.trajectory:
        data = read_spec(args.trajectory, "trajectory")
        keys = data.get("keyframes") if isinstance(data, dict) else data
        if not isinstance(keys, list) or not keys:
            raise UsageError(f"{args.trajectory}: expected a list of keyframes or {{\"keyframes\": [...]}}")
        return keys
    if not args.position:
        raise UsageError("give --position x,y,z or --trajectory FILE")
    return [{"frame": 0, "position": _vector(args.position, "position")}]


def cmd_viz(args: argparse.Namespace) -> int:
    outputs = write_viz(args.workspace, row=args.row, reference=args.reference)
    report = write_report(args.workspace, outputs)
    print(f"wrote {len(outputs)} outputs to {args.workspace / 'out' / 'viz'}/ and {report} (open it in a browser)")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    path = write_recording(args.workspace, args.output, stride=args.stride)
    print(f"wrote {path}; open it with: rerun {path}")
    if args.serve:
        serve(path)
    return 0


def cmd_apps(args: argparse.Namespace) -> int:
    results = load_results(args.workspace)
    if args.clean_edges:
        results = clean_results(results)
    out = args.output or args.workspace / "out" / args.app
    if args.app == "insert":
        size = _vector(args.size, "size", None)
        kind, mesh = (args.object, None) if args.object in ("box", "sphere") else ("mesh", args.object)
        if kind == "box" and len(size) == 1:
            size = size * 3
        red, green, blue = _vector(args.color, "color")
        obj = InsertedObject(kind, tuple(size), _keyframes(args), (red, green, blue), mesh)
        visible = write_insert(results, obj, out)
        print(f"wrote {out}/ ({len(results.names)} frames, insert.mp4); the object is visible on "
              f"{visible:.0%} of the pixels it covers")
    elif args.app == "light":
        red, green, blue = _vector(args.color, "color")
        light = PointLight(_keyframes(args), (red, green, blue), args.intensity)
        write_light(results, light, out, args.ambient, args.shadows)
        print(f"wrote {out}/ ({len(results.names)} frames, light.mp4)")
    else:
        if args.proxies is not None:
            proxies = load_proxies(args.proxies)
        else:
            proxies = fit_and_save_proxies(results, args.keyframe_masks, out, args.margin, args.depth_margin)
            keys = ", ".join(f"{p.name} {len(p.keyframes)}" for p in proxies)
            print(f"fitted {len(proxies)} box proxies (keyframes: {keys}) -> {out / 'proxies.yaml'} "
                  "(edit it and re-run with --proxies)")
        labels = write_segment(results, proxies, out)
        shares = ", ".join(f"{p.name} {np.mean(labels == k):.1%}" for k, p in enumerate(proxies))
        print(f"wrote {out}/ ({len(results.names)} frames, segment.mp4, labels.npz); pixels: {shares}")
    return 0
