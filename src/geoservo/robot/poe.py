"""The paper's product-of-exponentials kinematics (Section 4.1), independent of pinocchio.

``g(q) = (prod_i exp(hat(xi_i) q_i)) g(0)`` with spatial screw axes ``xi_i = (-w_i x p_i, w_i)``
of each revolute joint at the zero configuration, and the body Jacobian
``J_b = [Ad^-1_{g(q)} xi'_1, ..., Ad^-1_{g(q)} xi'_n]`` with
``xi'_i = Ad_{exp(xi_1 q_1) ... exp(xi_{i-1} q_{i-1})} xi_i`` (Murray, Li, Sastry 1994).
The screw axes are read straight from the URDF joint table.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.lie import SE3


def _attr(element: ET.Element, child: str, key: str, default: str) -> str:
    node = element.find(child)
    if node is None:
        return default
    return node.get(key, default)


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split()]


@dataclass(frozen=True)
class ProductOfExponentials:
    """Screw axes (n, 6) in the base frame at q = 0, and the zero-configuration flange pose."""

    screws: FloatArray
    g0: SE3

    @staticmethod
    def from_urdf(path: Path, tip: str = "link6") -> ProductOfExponentials:
        """Read the serial chain from the URDF's revolute joints up to ``tip``."""
        root = ET.parse(path).getroot()
        by_child = {_attr(j, "child", "link", ""): j for j in root.findall("joint")}
        chain = []
        link = tip
        while link in by_child:
            chain.append(by_child[link])
            link = _attr(by_child[link], "parent", "link", "")
        chain.reverse()
        T = SE3.identity()
        screws = []
        for joint in chain:
            xyz = _floats(_attr(joint, "origin", "xyz", "0 0 0"))
            rpy = _floats(_attr(joint, "origin", "rpy", "0 0 0"))
            T = T @ SE3.from_xyz_rpy(xyz, rpy)
            if joint.get("type") in ("revolute", "continuous"):
                w = T.rotation @ np.array(_floats(_attr(joint, "axis", "xyz", "1 0 0")))
                screws.append(np.concatenate([-np.cross(w, T.translation), w]))
        return ProductOfExponentials(np.array(screws), T)

    def forward_kinematics(self, q: ArrayLike) -> SE3:
        """``g(q)``: flange pose in the base frame."""
        g = SE3.identity()
        for xi, qi in zip(self.screws, np.asarray(q, dtype=np.float64), strict=True):
            g = g @ SE3.exp(xi * qi)
        return g @ self.g0

    def body_jacobian(self, q: ArrayLike) -> FloatArray:
        """``J_b(q)`` (6, n), rows (v, w), columns per joint."""
        qv = np.asarray(q, dtype=np.float64)
        prefix = SE3.identity()
        cols = []
        for xi, qi in zip(self.screws, qv, strict=True):
            cols.append(prefix.adjoint() @ xi)
            prefix = prefix @ SE3.exp(xi * qi)
        J_s = np.stack(cols, axis=1)
        g = prefix @ self.g0
        return g.inverse().adjoint() @ J_s
