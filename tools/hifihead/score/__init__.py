"""Accuracy scorers against simulated-capture ground truth: geometry (mm) and UV albedo."""
