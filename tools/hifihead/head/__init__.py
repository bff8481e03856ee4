"""Head completion and accessories (paper: "Full Head Rig Creation"): the head PCA model over
regions B u C, its regression to a fitted face, eyes and teeth placed from reference points,
and the UV tiles beyond the face map."""
