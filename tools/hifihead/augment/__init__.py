"""3DMM augmentation (paper: "Morphable Model Augmentation").

``generate``: a virtual, deterministic set of augmented face shapes (region replacement,
rigid perturbation, mirroring), any member computed from (seed, index) on demand;
``iterative``: the stochastic iterative 3DMM construction (Algorithm 1) over such a set.
"""
