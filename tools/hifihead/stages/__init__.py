"""Thin click wrappers, one module per stage; the work happens in the libraries."""
