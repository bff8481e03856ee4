"""Rendering: ray-cast visibility, UV-space rasterisation and shading on the CPU."""
