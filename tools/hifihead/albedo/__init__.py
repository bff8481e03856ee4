"""Global PCA albedo model over UV tile 0 (the face map) of the morphable model."""
