"""Benchmarks run by `arcell bench NAME`."""
