"""Synthetic data with ground truth: a textured head population and an RGB-D selfie simulator."""
