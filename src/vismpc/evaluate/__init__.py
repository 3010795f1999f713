"""Benchmarks of the papers: task suites, closed-loop runs, reports."""
