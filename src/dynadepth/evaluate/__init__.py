"""The evaluation protocol: every method on every sequence (harness.py, `dynadepth eval`, with the sequences
it finds in sequences.py, its scoring in scoring.py and its tables in tables.py) and the method benchmark
(bench.py, `dynadepth bench method`). Both run the pipeline; the scores are dynadepth.metrics."""
