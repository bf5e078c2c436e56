"""The test-time training loop: a depth model and a motion model fitted to one video, step by step, with
the learning-rate schedule, checkpoints (:mod:`dynadepth.optimize.checkpoints`), a clean stop
(:mod:`dynadepth.optimize.stopping`) and the dense predictions. What a step minimises is
:mod:`dynadepth.optimize.objective`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dynadepth.config import RUNTIME_FIELDS, TrainConfig, identity_of
from dynadepth.geometry import pixel_grid, unproject, unproject_points
from dynadepth.io.errors import UsageError
from dynadepth.model import SceneFlowMLP
from dynadepth.model.depth import residual_depth_model
from dynadepth.model.motion import make_motion
from dynadepth.optimize.checkpoints import read_checkpoint, write_checkpoint
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.optimize.objective import TERMS, Objective, near_depth, prior_depth_sample, sample_map, scene_normalizer
from dynadepth.optimize.observability import observability_map
from dynadepth.optimize.schedule import lr_factor
from dynadepth.optimize.stopping import stop_on_first_interrupt, stop_requested
from dynadepth.progress import Progress
from dynadepth.runtime import Precision, choose_precision, resolve_device

log = logging.getLogger(__name__)


class Trainer(Objective):
    """Owns the models, optimisers, sampling RNG and step counter; checkpointable and resumable."""

    def __init__(self, inputs: ClipInputs, config: TrainConfig, depth_model: torch.nn.Module | None = None) -> None:
        """``depth_model`` (frame indices, images, prior) -> depth; by default a fresh ResidualDepth."""
        self.device = resolve_device(config.runtime.device)
        config = config.replace(segment_frames=0).for_clip(inputs.frames)  # one model: this clip's length
        self.inputs, self.config = inputs.to(self.device), config
        torch.manual_seed(config.schedule.seed)
        self.normalizer = scene_normalizer(self.inputs)
        self.near = near_depth(self.inputs)
        self.median_depth = float(prior_depth_sample(self.inputs).median())  # log L_disp's unit: radius / this
        depth_model = depth_model or residual_depth_model(inputs.frames, config)
        self.depth_model = depth_model.to(self.device)
        self.mlp = SceneFlowMLP(self.normalizer, width=config.motion.mlp_width,
                                output_scale=config.motion.mlp_output_scale).to(self.device)
        self.motion = make_motion(config.motion.model, self.mlp)
        self.warmup_steps = config.warmup_steps(self.motion.learned)  # the MLP alone first; none without one
        self.total_steps = config.total_steps(self.motion.learned)
        direct = ("log_scale", "deformation", "detail")  # few, directly acting parameters: lr_scale
        groups = [{"params": [p for n, p in self.depth_model.named_parameters() if n not in direct],
                   "lr": config.depth.lr_depth}]
        params = [p for n, p in self.depth_model.named_parameters() if n in direct]
        if params:
            groups.append({"params": params, "lr": config.depth.lr_scale or config.depth.lr_depth})
        self.depth_optimizer = torch.optim.Adam(groups, betas=(0.9, 0.999))
        self.mlp_optimizer = torch.optim.Adam(self.mlp.parameters(), lr=config.motion.lr_mlp, betas=(0.9, 0.999))
        for optimizer in (self.mlp_optimizer, self.depth_optimizer):
            for group in optimizer.param_groups:
                group["base_lr"] = group["lr"]
        self.generator = torch.Generator().manual_seed(config.schedule.seed)
        self.step = 0
        self.history: list[dict] = []
        height, width = inputs.size
        self.grid = pixel_grid(height, width, device=self.device).reshape(-1, 2)
        self.precision = self._choose_precision()
        self.motion.use_bf16(self.precision.mlp_bf16)
        self._frozen_depth: Tensor | None = None  # every frame's depth while the warm-up holds it fixed
        self.observable = self._observability()

    def _observability(self) -> Tensor | None:
        """The observability map of the motion masks' objects when ``observability_gate`` asks for it."""
        data = self.inputs
        moving = data.motion_mask if data.motion_mask is not None else data.dynamic_mask
        if self.config.losses.observability_gate == "none" or moving is None:
            return None
        gate = observability_map(data, moving.cpu().numpy(), self.config.schedule.gaps, self.config.schedule.seed)
        return torch.from_numpy(gate).to(self.device)

    def _choose_precision(self) -> Precision:
        """bf16 or fp32 for the MLP and the depth model (config ``bf16``, ``bf16_depth``: auto
        measures both at this run's batch shape, :mod:`dynadepth.runtime`), and the CPU threads."""
        cfg, data = self.config, self.inputs
        window = 2 if cfg.schedule.one_pair_per_step else min(cfg.schedule.window, data.frames)
        height, width = data.size
        anchors, pixels = max(window - 1, 1), cfg.schedule.pixels or self.grid.shape[0]
        probe = torch.Generator(device="cpu").manual_seed(12345)  # never the run's own random streams
        points = torch.randn(anchors, pixels, 3, generator=probe).to(self.device) * (0.3 * self.normalizer.radius)
        points = points + points.new_tensor(self.normalizer.centre)
        times = torch.arange(anchors, dtype=points.dtype, device=self.device)[:, None]

        def mlp(bf16: bool, fraction: float) -> None:
            n = max(1, round(pixels * fraction))
            with self._autocast(bf16):
                out = self.mlp(points[:, :n], times).float()
            out.sum().backward()

        def depth(bf16: bool, fraction: float) -> None:  # a fraction of the window's frames, then of one's rows
            frames = max(1, math.floor(window * fraction))
            rows = height if frames > 1 else min(height, max(8, 8 * math.ceil(height * window * fraction / 8)))
            idx = torch.arange(frames)
            with self._autocast(bf16):
                out = self.depth_model(idx, data.images[idx, :, :rows], data.prior[idx, :, :rows]).float()
            out.mean().backward()

        workloads: dict = {}
        requested = {}
        if self.motion.learned:
            workloads["mlp"], requested["mlp"] = mlp, cfg.runtime.bf16
        if any(p.requires_grad for p in self.depth_model.parameters()):
            workloads["depth"], requested["depth"] = depth, cfg.runtime.bf16_depth
        shape = (f"mlp {anchors}x{pixels} width {cfg.motion.mlp_width} | depth {type(self.depth_model).__name__} "
                 f"{window}x{height}x{width}")
        choice = choose_precision(requested, workloads, self.device, shape)
        self.mlp.zero_grad(set_to_none=True)
        self.depth_model.zero_grad(set_to_none=True)
        return choice


    # -- the loop ------------------------------------------------------------------------------------
    def train(self, checkpoint: Path | None = None, stop_after: int | None = None,
              callback: Callable[[Trainer], None] | None = None, every: int = 25) -> None:
        """Run to the end of the schedule (or ``stop_after`` more steps), checkpointing on the way;
        ``callback(trainer)`` runs every ``every`` steps (e.g. to evaluate against ground truth).

        Raises KeyboardInterrupt at a step boundary, after writing the checkpoint, when a stop was
        requested (a first Ctrl-C, or :func:`request_stop`)."""
        with stop_on_first_interrupt():
            self._train(checkpoint, stop_after, callback, every)

    def _train(self, checkpoint, stop_after, callback, every) -> None:
        cfg = self.config
        total = self.total_steps
        last_save = time.monotonic()
        bar = Progress(f"optimize ({cfg.motion.model})", total, "steps", log, initial=self.step)
        end = total if stop_after is None else min(total, self.step + stop_after)
        while self.step < end:
            if stop_requested():
                bar.close()
                if checkpoint is not None:
                    self.save(checkpoint)
                    log.warning("optimize: stopped at step %d of %d; checkpoint %s (run again to continue)",
                                self.step, total, checkpoint)
                raise KeyboardInterrupt(f"stopped at step {self.step} of {total}")
            warmup = self.step < self.warmup_steps
            if warmup and self._frozen_depth is None:  # the depth model does not change until the joint phase
                data = self.inputs
                with torch.no_grad():
                    self._frozen_depth = torch.cat([self._depth(chunk, data.images[chunk], data.prior[chunk])
                                                    for chunk in torch.arange(data.frames).split(cfg.schedule.window)])
            elif not warmup:
                self._frozen_depth = None
            factor = lr_factor(self.step, self.warmup_steps, total, cfg.schedule.final_lr_fraction)
            for optimizer in (self.mlp_optimizer, self.depth_optimizer):
                for group in optimizer.param_groups:
                    group["lr"] = group["base_lr"] * factor
            start, pair = self._draw()
            beta = 0.0 if warmup else cfg.losses.beta
            values = self.window_losses(start, train_depth=not warmup, beta=beta, pair=pair)
            self.mlp_optimizer.zero_grad(set_to_none=True)
            self.depth_optimizer.zero_grad(set_to_none=True)
            if values["total"].requires_grad:
                values["total"].backward()
                if self.motion.learned:
                    self.mlp_optimizer.step()
                if not warmup:
                    self.depth_optimizer.step()
            self.step += 1
            record: dict[str, Any] = {"step": self.step, "phase": "warmup" if warmup else "joint"}
            record |= {k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in values.items()}
            if not all(math.isfinite(record[k]) for k in TERMS):
                raise FloatingPointError(f"loss became {record} at step {self.step}; lower the learning rates")
            self.history.append(record)
            bar.update(1, f"{record['phase']}: " + ", ".join(f"{k} {record[k]:.4g}" for k in TERMS),
                       {k[:4]: f"{record[k]:.3g}" for k in TERMS})
            if callback is not None and self.step % every == 0:
                callback(self)
            if checkpoint is not None and time.monotonic() - last_save > 60 * cfg.runtime.checkpoint_minutes:
                self.save(checkpoint)
                last_save = time.monotonic()
        last = self.history[-1] if self.history else None
        bar.close(", ".join(f"{k} {last[k]:.4g}" for k in TERMS) if last else "")
        self._frozen_depth = None
        if checkpoint is not None:
            self.save(checkpoint)

    def _draw(self) -> tuple[int, tuple[int, int] | None]:
        """A random window start, or with ``one_pair_per_step`` a random pair (i, i + k)."""
        n = self.inputs.frames
        if not self.config.schedule.one_pair_per_step:
            last = max(n - self.config.schedule.window, 0)
            if not self.config.schedule.even_windows:
                return int(torch.randint(0, last + 1, (1,), generator=self.generator)), None
            start = int(torch.randint(1 - self.config.schedule.window, n, (1,), generator=self.generator))
            return min(max(start, 0), last), None
        pairs = sorted(self.inputs.flows)
        i, j = pairs[int(torch.randint(0, len(pairs), (1,), generator=self.generator))]
        return i, (i, j)

    # -- checkpoints ---------------------------------------------------------------------------------
    def state(self) -> dict:
        return {"step": self.step, "config": self.config.to_dict(), "depth_model": self.depth_model.state_dict(),
                "mlp": self.mlp.state_dict(), "depth_optimizer": self.depth_optimizer.state_dict(),
                "mlp_optimizer": self.mlp_optimizer.state_dict(), "generator": self.generator.get_state(),
                "torch_rng": torch.get_rng_state(), "history": self.history, "precision": self.precision.to_dict()}

    def save(self, path: Path) -> None:
        """Write a checkpoint atomically (a killed run never leaves a half-written one), with its digest in
        ``path``.sum (see :func:`write_checkpoint`)."""
        write_checkpoint(path, self.state())
        log.debug("checkpoint at step %d -> %s", self.step, path)

    def load(self, path: Path) -> None:
        """Continue from the checkpoint ``path`` (:func:`read_checkpoint`: raises DamagedCheckpoint when its bytes
        are not those written)."""
        state = read_checkpoint(path)
        # a field added since the checkpoint was made counts as its default (what that run used)
        usual = TrainConfig().to_dict()
        saved = usual | state["config"]
        then, now = identity_of(saved), self.config.identity()
        if then != now:  # a field left out of one identity (at its usual value) counts as that value
            changed = sorted(k for k in then.keys() | now.keys() if then.get(k, usual[k]) != now.get(k, usual[k]))
            raise UsageError(f"{path}: checkpoint was made with another config ({', '.join(changed)} differ); "
                             "rerun without `resume` or delete the checkpoint")
        now = self.config.to_dict()
        moved = {k: (saved.get(k), now[k]) for k in RUNTIME_FIELDS if saved.get(k) != now[k]}
        if moved:
            log.info("continuing %s with other run settings: %s", path,
                     ", ".join(f"{k} {a} -> {b}" for k, (a, b) in moved.items()))
        self._resume_precision(path, state.get("precision"))
        self.step = state["step"]
        self.depth_model.load_state_dict(state["depth_model"])
        self.mlp.load_state_dict(state["mlp"])
        self.depth_optimizer.load_state_dict(state["depth_optimizer"])
        self.mlp_optimizer.load_state_dict(state["mlp_optimizer"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.history = state["history"]

    def _resume_precision(self, path: Path, saved: dict | None) -> None:
        """Continue with the precision and threads the checkpoint's steps ran with (on the same device), so that
        the resumed run is the uninterrupted one to the bit even where this start measured another choice
        (a busy machine's timings are not cached, and fp32 sums differ between thread counts)."""
        if not saved or saved.get("device") != self.precision.device:
            return
        then = Precision(**saved)
        now = self.precision
        if (then.mlp_bf16, then.depth_bf16, then.threads) == (now.mlp_bf16, now.depth_bf16, now.threads):
            return
        log.info("continuing %s with the precision it was made with: %s (chosen now: %s)", path, then.describe(),
                 now.describe())
        self.precision = dataclasses.replace(then, source="checkpoint")
        self.motion.use_bf16(self.precision.mlp_bf16)
        if self.device.type == "cpu":
            torch.set_num_threads(then.threads)

    # -- dense outputs -------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_depth(self) -> np.ndarray:
        """(N, H, W) float32 dense depth of every frame."""
        data = self.inputs
        out = [self._depth(torch.tensor([i]), data.images[i:i + 1], data.prior[i:i + 1])[0, 0]
               for i in range(data.frames)]
        return torch.stack(out).float().cpu().numpy()

    @torch.no_grad()
    def predict_scene_flow_over(self, depth: np.ndarray, i: int, k: int) -> np.ndarray | None:
        """(H, W, 3) S_{i->i+k} in world units: frame i's points carried k steps by the scene-flow MLP
        (X_i, then X + G(X, i), X + G(X, i + 1), ...), zero for the static model, None for a model that
        reads its scene flow off the input flow (it exists only between frames joined by flow)."""
        data = self.inputs
        points = unproject(torch.from_numpy(depth[i]).to(self.device), data.K[i], data.world_from_cam[i])
        points = points.reshape(-1, 3)
        carried = self.motion.carry(points, i, k)
        if carried is None:
            return None
        return (carried - points).reshape(*data.size, 3).float().cpu().numpy()

    def predict_scene_flow(self, depth: np.ndarray) -> np.ndarray:
        """(N - 1, H, W, 3) dense S_{i->i+1} in world units, from the motion model."""
        return np.stack(list(self.iter_scene_flow(depth)))

    @torch.no_grad()
    def iter_scene_flow(self, depth: np.ndarray):
        """S_{i->i+1} (H, W, 3) for i = 0 .. N - 2 in turn, as :meth:`predict_scene_flow` (one frame in memory)."""
        data = self.inputs
        height, width = data.size
        for i in range(data.frames - 1):
            points = unproject(torch.from_numpy(depth[i]).to(self.device), data.K[i], data.world_from_cam[i])
            points = points.reshape(-1, 3)
            flow3d = self.motion.step(points, float(i))
            if flow3d is None and (i, i + 1) not in data.flows:
                flow3d = torch.zeros_like(points)
            elif flow3d is None:  # a model reading the flow: frame i + 1's points at the flow's targets
                target_uv = self.grid + data.flows[(i, i + 1)].reshape(-1, 2)
                d_next, _ = sample_map(torch.from_numpy(depth[i + 1]).to(self.device)[None], target_uv)
                target = unproject_points(target_uv, d_next[:, 0], data.K[i + 1], data.world_from_cam[i + 1])
                flow3d = self.motion.scene_flow(points, i, i + 1, target)
            yield flow3d.reshape(height, width, 3).float().cpu().numpy()
