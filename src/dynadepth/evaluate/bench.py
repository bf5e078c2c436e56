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
from dynadepth.evaluate.harness import score_workspace
from dynadepth.metrics.errors import evaluate_sequence
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.optimize.objective import unroll_lengths
from dynadepth.optimize.trainer import Trainer
from dynadepth.pipeline import run, training_inputs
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
    literature's metrics (``field``: scale-and-shift Abs Rel and delta1, TAE; harness.field_metrics)."""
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
