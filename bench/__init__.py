"""Latency and cost measurements, as ratios measured side by side in one run."""
