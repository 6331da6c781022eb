"""Benchmarks: component timings of the pipeline (`russ-sim bench`)."""
