"""Accuracy metrics of SLAM trajectories: Kümmerle relations and ground-truth errors."""
