"""Benchmarks of tae-stress; each writes its figures as JSON under ``benchmarks/results/``."""
