"""Eta selection against latency budgets from traces, true scores and latency profiles (no torch)."""
