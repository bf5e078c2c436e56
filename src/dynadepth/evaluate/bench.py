"""`dynadepth bench method`: the acceptance numbers of the method, measured, printed as JSON + a table.

- cube (the paper's Sec. 5.1), GT flow and cameras: ours vs the analytic scene-flow baseline;
- room with the simulated prior: prior, ours, ours without L_prior, static (CVD-style);
- the cost of a training step and its parts (depth network, MLP, losses);
- windowed batching against one pair per step, at the same number of scored pairs.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import torch

from dynadepth.config import TrainConfig, make_config
from dynadepth.evaluate.scoring import score_workspace
from dynadepth.metrics.errors import evaluate_sequence, scene_flow_cell
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.optimize.objective import unroll_lengths
from dynadepth.optimize.trainer import Trainer
from dynadepth.pipeline import run, training_inputs
from dynadepth.runtime import describe_machine
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder

log = logging.getLogger(__name__)


def _scene_folder(root: Path, name: str, seed: int, frames: int, size: tuple[int, int]) -> Path:
    folder = root / f"{name}_{seed}"
    if not (folder / "meta.json").is_file():
        write_sintel_folder(render_clip(make_scene(name, frames=frames, height=size[0], width=size[1], seed=seed)),
                            folder)
    return folder


def accuracy(root: Path, seed: int, preset: str, frames: int, size: tuple[int, int],
             overrides: list[str]) -> dict:
    """Final-depth metrics of every method on cube and room at one seed, each run's scene flow scored
    against the exact one (``scene_flow``: gap_1 and gap_8, as `dynadepth run` writes them), and the
    literature's metrics (``field``: scale-and-shift Abs Rel and delta1, TAE; scoring.field_metrics)."""
    out: dict = {}
    runs: dict[str, dict[str, dict[str, Any]]] = {"cube": {"ours": {}, "analytic": {"motion": "analytic"}},
            "room": {"ours": {}, "ours-noprior": {"beta": 0.0}, "static": {"motion": "static"}}}
    for scene, methods in runs.items():
        folder = _scene_folder(root, scene, seed, frames, size)
        out[scene] = {}
        for method, fields in methods.items():
            ws = root / f"ws_{scene}_{seed}_{method}"
            metrics = run(folder, ws, make_config(preset, overrides, **fields), preset=preset, resume=False)
            if "prior" not in out[scene]:
                out[scene]["prior"] = metrics["init"] | {
                    "field": score_workspace(ws, folder, scale="median", prior_only=True)["field"]}
            out[scene][method] = metrics["final"] | {"seconds": metrics["seconds"],
                                                     "scene_flow": metrics.get("scene_flow", {}),
                                                     "field": score_workspace(ws, folder, scale="median")["field"]}
            log.info("%s seed %d %s: L1 rel %.4f", scene, seed, method, metrics["final"]["full"]["l1_rel"])
    return out


def checks(result: dict) -> dict[str, bool]:
    """The method benchmark's acceptance criteria on one seed's accuracy result."""
    cube, room = result["cube"], result["room"]

    def l1(scene, method, region="full"):
        return scene[method][region]["l1_rel"]

    return {
        "cube: ours L1 rel <= 0.03": l1(cube, "ours") <= 0.03,
        "cube: analytic >= 3x worse than ours": l1(cube, "analytic") >= 3 * l1(cube, "ours"),
        "room: ours >= 40% better than prior (Full)": l1(room, "ours") <= 0.6 * l1(room, "prior"),
        "room: ours >= 40% better than prior (Dynamic)":
            l1(room, "ours", "dynamic") <= 0.6 * l1(room, "prior", "dynamic"),
        "room: without L_prior is worse": l1(room, "ours-noprior") > l1(room, "ours"),
        "room: static is worse on Dynamic": l1(room, "static", "dynamic") > l1(room, "ours", "dynamic"),
    }


def workspace_inputs(folder: Path, config: TrainConfig) -> ClipInputs:
    """A synthetic folder's clip as every run trains on it (pipeline.training_inputs), in a workspace beside it."""
    return training_inputs(folder, folder.parent / f"ws_{folder.name}_inputs", config, gt=str(folder))


def step_cost(folder: Path, config: TrainConfig, repeats: int = 5) -> dict:
    """Seconds per joint training step and its parts (medians over ``repeats``), in the precision the run
    chooses (``precision``), and the MLP's and depth network's parts in fp32 and in bf16 (forced)."""
    inputs = workspace_inputs(folder, config)
    trainer = Trainer(inputs, config)
    frames = torch.arange(min(config.schedule.window, inputs.frames))

    def timed(fn) -> float:
        fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return sorted(times)[len(times) // 2]

    points = torch.randn(len(frames) - 1, config.schedule.pixels or inputs.size[0] * inputs.size[1], 3)
    anchor_t = torch.arange(len(frames) - 1, dtype=torch.float32)[:, None]
    window = [int(f) for f in frames]
    lengths = unroll_lengths(window[:-1], {f: n for n, f in enumerate(window)}, config.schedule.gaps)  # as in a window

    def parts(model: Trainer) -> tuple[float, float]:
        def depth_only():
            model._depth(frames, inputs.images[frames], inputs.prior[frames]).mean().backward()

        def mlp_only():
            sum(s.sum() for s in model.motion.unrolled(points, anchor_t, lengths)).backward()

        return timed(depth_only), timed(mlp_only)

    def full_step():
        trainer.window_losses(0, train_depth=True, beta=config.losses.beta)["total"].backward()

    def frozen_depth_step():
        trainer.window_losses(0, train_depth=False, beta=config.losses.beta)["total"].backward()

    step, frozen = timed(full_step), timed(frozen_depth_step)
    depth, mlp = parts(trainer)
    out: dict[str, Any] = {"step_s": step, "depth_network_s": depth, "mlp_s": mlp,
                           "losses_and_rest_s": max(frozen - mlp, 0.0), "precision": trainer.precision.to_dict()}
    for name in ("fp32", "bf16"):
        forced = "true" if name == "bf16" else "false"
        other_depth, other_mlp = parts(Trainer(inputs, config.replace(bf16=forced, bf16_depth=forced)))
        out[f"mlp_{name}_s"], out[f"depth_{name}_s"] = other_mlp, other_depth
    out["bf16_speedup"] = out["mlp_fp32_s"] / out["mlp_bf16_s"]
    out["depth_bf16_speedup"] = out["depth_fp32_s"] / out["depth_bf16_s"]
    return out


PAPER_SCHEDULE = {"one_pair_per_step": True, "pixels": 0, "warmup_epochs": 1, "joint_epochs": 1}
"""The paper's schedule as the paper runs it: one pair per step, every pixel. Its 5 + 20 epochs of 2000 pairs
take days on 2 CPU cores, so the benchmark runs it for as many epochs as it is given (default 1 + 1)."""


def batching(folder: Path, preset: str, overrides: list[str], paper: dict | None = None) -> dict:
    """Our schedule against the paper's at equal final error.

    The paper's arm (PAPER_SCHEDULE, ``paper`` overriding its epochs or pairs; the preset's other settings)
    runs to its end: its final L1 rel is the target. Ours runs the preset's full schedule, evaluated every
    25 steps (evaluation time excluded), timed until it first reaches that target: ``speedup`` is the
    paper arm's seconds over ours.
    """
    inputs = workspace_inputs(folder, make_config(preset, overrides))
    if inputs.dynamic_mask is None or inputs.gt_depth is None:
        raise ValueError(f"{folder}: the batching comparison needs a synthetic clip's depth and motion masks")
    dynamic, truth = inputs.dynamic_mask.numpy(), inputs.gt_depth

    def l1(trainer: Trainer) -> float:
        return evaluate_sequence(trainer.predict_depth(), truth, dynamic)["full"]["l1_rel"]

    fields: dict[str, Any] = PAPER_SCHEDULE | (paper or {})
    baseline = Trainer(inputs, make_config(preset, overrides, **fields))
    start = time.perf_counter()
    baseline.train()
    paper_seconds, target = time.perf_counter() - start, l1(baseline)
    out: dict = {"paper_schedule": fields | {"pairs_per_epoch": baseline.config.schedule.pairs_per_epoch},
                 "paper": {"seconds": paper_seconds, "l1_rel_full": target, "optimizer_steps": baseline.step}}

    trainer = Trainer(inputs, make_config(preset, overrides))
    clock: dict[str, Any] = {"train": 0.0, "last": time.perf_counter(), "reached": None, "curve": []}

    def probe(t: Trainer) -> None:
        clock["train"] += time.perf_counter() - clock["last"]
        error = l1(t)
        clock["curve"].append((t.step, clock["train"], error))
        if clock["reached"] is None and error <= target:
            clock["reached"] = clock["train"]
        clock["last"] = time.perf_counter()

    trainer.train(callback=probe)
    reached = clock["reached"]
    out["ours"] = {"seconds": clock["train"], "l1_rel_full": clock["curve"][-1][2] if clock["curve"] else l1(trainer),
                   "optimizer_steps": trainer.step}
    out["time_to_error"] = {"target_l1_rel": target, "paper_seconds": paper_seconds, "ours_seconds": reached,
                            "curve": clock["curve"]}
    out["speedup"] = None if reached is None else paper_seconds / reached
    return out


def report(result: dict) -> str:
    """The Markdown tables and the lines ``dynadepth bench method`` prints after its JSON, from that JSON."""
    lines: list[str] = []

    def say(text: str = "") -> None:
        lines.append(text)

    for seed, entry in result["seeds"].items():
        say(f"\n### seed {seed}: L1 rel (Full / Dynamic / Static)\n")
        say("| scene | method | Full | Dynamic | Static | scene flow static, moving / true motion: gap 1 | gap 8 "
              "| time |\n|---|---|---|---|---|---|---|---|")
        for scene, methods in entry["accuracy"].items():
            for method, m in methods.items():
                cells = " | ".join(f"{m[r]['l1_rel']:.4f}" for r in ("full", "dynamic", "static"))
                flow = " | ".join(scene_flow_cell(m.get("scene_flow", {}).get(g, {})) for g in ("gap_1", "gap_8"))
                say(f"| {scene} | {method} | {cells} | {flow} | {m.get('seconds', 0):.0f} s |")
        say("\nthe field's metrics: SSI Abs Rel Full / Dynamic / Static, SSI δ<1.25, TAE; scene flow gap 1 on "
              "moving pixels: EPE3D, Acc3DS, Acc3DR, Outliers3D\n")
        say("| scene | method | SSI Abs Rel | SSI δ<1.25 | TAE | EPE3D | Acc3DS | Acc3DR | Outliers3D |\n"
              "|---|---|---|---|---|---|---|---|---|")
        for scene, methods in entry["accuracy"].items():
            for method, m in methods.items():
                ssi, flow = m.get("field", {}).get("ssi", {}), m.get("scene_flow", {}).get("gap_1", {})

                def cell(value, digits=4):
                    return "–" if value is None else f"{value:.{digits}f}"

                abs_rel = " / ".join(cell(ssi.get(r, {}).get("abs_rel")) for r in ("full", "dynamic", "static"))
                say(f"| {scene} | {method} | {abs_rel} | {cell(ssi.get('full', {}).get('delta1'), 3)} | "
                      f"{cell(m.get('field', {}).get('tae'))} | {cell(flow.get('epe3d'))} | "
                      f"{cell(flow.get('acc3d_strict'), 3)} | {cell(flow.get('acc3d_relaxed'), 3)} | "
                      f"{cell(flow.get('outliers3d'), 3)} |")
        say()
        for name, ok in entry["checks"].items():
            say(f"- [{'x' if ok else ' '}] {name}")
    say(f"\nmachine: {describe_machine(result['machine'])}")
    if result["cpu_steal"] is not None:
        say(f"CPU steal during the benchmark: {100 * result['cpu_steal']:.1f}% of the machine's CPU time")
    if "step_cost" in result:
        c = result["step_cost"]
        p = c["precision"]
        say(f"precision chosen: MLP {'bf16' if p['mlp_bf16'] else 'fp32'}, depth network "
              f"{'bf16' if p['depth_bf16'] else 'fp32'}, {p['threads']} thread(s) ({p['source']})")
        say(f"step: {c['step_s']:.3f} s (depth network {c['depth_network_s']:.3f} s, MLP {c['mlp_s']:.3f} s, "
              f"losses and the rest {c['losses_and_rest_s']:.3f} s); MLP bf16 {c['mlp_bf16_s']:.3f} s vs fp32 "
              f"{c['mlp_fp32_s']:.3f} s ({c['bf16_speedup']:.1f}x); depth network bf16 {c['depth_bf16_s']:.3f} s vs "
              f"fp32 {c['depth_fp32_s']:.3f} s ({c['depth_bf16_speedup']:.1f}x)")
    if "batching" in result:
        b, t = result["batching"], result["batching"]["time_to_error"]
        reached = "never" if t["ours_seconds"] is None else f"{t['ours_seconds']:.0f} s"
        speedup = "n/a" if b["speedup"] is None else f"{b['speedup']:.1f}x"
        say(f"the paper's schedule ({b['paper_schedule']}): {t['paper_seconds']:.0f} s, "
              f"{b['paper']['optimizer_steps']} steps, L1 rel {t['target_l1_rel']:.4f}; ours reaches it in {reached} "
              f"(its full schedule: L1 rel "
              f"{b['ours']['l1_rel_full']:.4f} in {b['ours']['seconds']:.0f} s): speed-up {speedup}")
    return "\n".join(lines)
