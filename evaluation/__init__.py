"""Evaluation and benchmarks: what composes scenarios and policies to measure them."""
