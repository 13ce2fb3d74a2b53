"""Correspondence-pruning networks (LeCoT, OANet, CNe) as plain ``nn.Module``s, and their geometry."""

from .cne import CNeNet
from .geometry import (
    episym,
    essential_from_pose,
    normalize_keypoints,
    pseudo_intrinsics,
    skew,
    weighted_eight_point,
)
from .lecot import LeCoTNet
from .oanet import OANetNet

__all__ = [
    "LeCoTNet",
    "OANetNet",
    "CNeNet",
    "weighted_eight_point",
    "episym",
    "skew",
    "essential_from_pose",
    "normalize_keypoints",
    "pseudo_intrinsics",
]
