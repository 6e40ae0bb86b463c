"""Evaluation: benchmarks, metrics and conventions, reports, plots."""
