"""Head completion and accessories (paper: "Full Head Rig Creation"): the head PCA model over
regions B u C, its regression to a fitted face, eyes and teeth placed from reference points,
and the UV tiles beyond the face map."""

# head.json's format (head.pipeline writes it; head-textures and the rig read it): here, so that
# its readers need not import the completion (scipy.sparse)
HEAD_FORMAT = "hifihead.head/2"
