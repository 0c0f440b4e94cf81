"""Metrics, baselines and the paper's experiments."""
