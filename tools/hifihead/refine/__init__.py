"""refine-maps: pix2pix-style detail synthesis on the regional fit's hi-resolution maps.

Modules: ``networks`` (residual U-Net generator, PatchGAN discriminator), ``augment`` (region
replacement between heads, Reinhard colour transfer), ``degrade`` (the regional fit as the
training inputs' degradation, and a stand-in), ``patches`` (face-region patch bank),
``train`` (losses, time-budgeted training), ``package`` (the networks folder), ``infer``
(tiled inference), ``metrics`` (detail ratio, angular error).
"""
