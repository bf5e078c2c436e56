"""Evaluation against ground truth: the paper's depth metrics over Full, Dynamic and Static regions."""

from dynadepth.evaluate.metrics import depth_errors, evaluate_sequence, sequence_scale

__all__ = ["depth_errors", "evaluate_sequence", "sequence_scale"]
