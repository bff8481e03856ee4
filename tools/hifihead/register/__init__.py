"""Mesh registration: point-to-surface queries, rigid/similarity ICP, non-rigid ICP (NICP)."""
