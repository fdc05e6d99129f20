"""Benchmarks: dataset loaders, metrics, protocols, runners and reports."""
