"""The evaluation protocol: every method on every sequence (harness.py, `dynadepth eval`) and the method
benchmark (bench.py, `dynadepth bench method`). Both run the pipeline; the scores are dynadepth.metrics."""
