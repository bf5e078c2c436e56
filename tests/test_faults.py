"""Killed anywhere, rerun, same result: a few SIGKILLs of a run from an mp4 (benchmarks/bench_faults.py does 40+)."""

import pytest

from tests.benchmark_module import load_benchmark


@pytest.mark.slow
def test_kills_while_writing_mapping_and_checkpointing_each_rerun_to_the_uninterrupted_result(tmp_path, seed):
    bench = load_benchmark("bench_faults")
    video = bench.make_clip(tmp_path, frames=16, seed=seed % 1000)
    result = bench.run_trials(video, "sfm", tmp_path, kills=3, seed=seed, triggers=("write", "mapping", "checkpoint"),
                              repeat_reference=False)
    trials = result["trials"]
    assert [t["trigger"] for t in trials] == ["write", "mapping", "checkpoint"]
    assert all(t["killed"] for t in trials), f"seed {seed}: {trials}"
    assert {t["stage"] for t in trials[1:]} == {"cameras", "optimize"}, f"seed {seed}: {trials}"
    assert [t["outcome"] for t in trials] == ["identical"] * 3, f"seed {seed}: {trials}"
