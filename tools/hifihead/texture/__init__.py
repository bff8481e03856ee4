"""Reflectance synthesis: regional pyramid bases, de-lit texture extraction, regional fitting."""
