"""Morphable-model packages: import, storage and topology-derived data."""
