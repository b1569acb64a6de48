"""Prediction heads: camera (iterative pose refinement) and DPT (depth, world points)."""
