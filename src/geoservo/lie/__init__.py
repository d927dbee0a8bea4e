"""Matrix Lie groups SO(3) and SE(3) (paper Section 3.1, Definitions 2-6)."""

from geoservo.lie.se3 import SE3, ad, coad, hat, vee
from geoservo.lie.so3 import SO3, skew, unskew

__all__ = ["SE3", "SO3", "ad", "coad", "hat", "skew", "unskew", "vee"]
