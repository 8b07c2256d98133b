"""The Adaptive-WAM reference model in PyTorch (backbone, heads, scorer, planner) and its configs.

Importing the package does not import torch; the submodules that build networks do.
"""
