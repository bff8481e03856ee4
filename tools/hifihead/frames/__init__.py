"""Frame selection (paper section "Frame Selection"): landmarks, rough poses, screening, depth
preprocessing, rigidity and sharpness; ``pipeline.run`` is the stage."""
