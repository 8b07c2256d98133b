"""Simulated driving scenes (highway-env), a front-camera renderer and a NAVSIM-style evaluator (no torch)."""
