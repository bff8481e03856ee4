"""Fitting the morphable model to selected RGB-D views: initial fit (fit-init) and later stages."""
