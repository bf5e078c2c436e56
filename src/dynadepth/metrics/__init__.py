"""Scores of depth against ground truth (errors.py: the paper's depth metrics over Full, Dynamic and Static
regions, scene-flow end-point errors) and of a depth video against itself (temporal.py). Pure numpy: what
the optimize stage, the evaluation protocol and the benchmarks all score with."""

from dynadepth.metrics.errors import REGIONS, depth_errors, evaluate_sequence, scene_flow_errors, sequence_scale

__all__ = ["REGIONS", "depth_errors", "evaluate_sequence", "scene_flow_errors", "sequence_scale"]
