"""Damaged inputs for every reader a user's file or option reaches: dynadepth's own error naming the file,
or a correct result; never another exception or a hang (benchmarks/bench_fuzz.py runs 10,000 a reader)."""

import importlib.util

import pytest

from tests.benchmark_module import load_benchmark

pytestmark = pytest.mark.needs("hypothesis")


BENCH = load_benchmark("bench_fuzz") if importlib.util.find_spec("hypothesis") else None


@pytest.mark.parametrize("reader", sorted(BENCH.READERS) if BENCH else [])
def test_damaged_inputs_end_in_our_error_or_a_correct_result(reader, tmp_path, seed):
    result = BENCH.fuzz(BENCH.READERS[reader], cases=60, folder=tmp_path, seed=seed)
    assert result["valid_input"] == "result", result
    assert result["cases"] == 60 and result["crashes"] == 0 and result["hangs"] == 0, result["first"]
    assert result["errors"] > 0  # the mutations reach the reader's checks


def test_a_crash_is_told_from_our_own_error(tmp_path):
    """The harness itself: a reader raising an exception the CLI does not report, or one not naming the
    file, is a crash; a result failing the reader's check is one too."""
    def make(tmp):
        return b"1,2,3"

    cases = {"KeyError": (lambda p: {}["x"], lambda v: True), "unnamed": (lambda p: int("x"), lambda v: True),
             "wrong result": (lambda p: -1, lambda v: v > 0)}
    for name, (read, check) in cases.items():
        reader = BENCH.Reader(name, "input.txt", make, read, check)
        assert BENCH.run_case(reader, b"1,2,3", tmp_path)[0] == "crash", name
    named = BENCH.Reader("named", "input.txt", make, lambda p: (_ for _ in ()).throw(BENCH.DynadepthError(f"{p}: bad")),
                         lambda v: True)
    assert BENCH.run_case(named, b"1,2,3", tmp_path)[0] == "error"
