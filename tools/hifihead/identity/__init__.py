"""Identity features for an identity perceptual loss: face-recognition embeddings of aligned
face crops, differentiable w.r.t. the image (SFace in torch), and five-point alignment.

    from hifihead.identity import load_network, align, cosine
    net = load_network("sface")
    M = align.alignment_matrix(align.five_points(landmarks478))     # (2, 3)
    e = net.embed(align.warp(images, M[None], net.input_size))      # (B, 128)
"""

from . import align
from .network import FeatureNetwork, SFace, available_networks, cosine, load_network, register_network

__all__ = ["FeatureNetwork", "SFace", "align", "available_networks", "cosine", "load_network",
           "register_network"]
