"""The visual shapes of a URDF's links (cylinders, boxes, spheres), for drawing the arm.

Pure: parses the XML, no I/O beyond reading the file. Meshes are not read (the shipped
xArm6 URDF has none); a link with a mesh visual is drawn by its frame alone.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoservo._types import FloatArray
from geoservo.lie import SE3

log = logging.getLogger(__name__)

SHAPES = ("cylinder", "box", "sphere")


@dataclass(frozen=True)
class LinkVisual:
    """One visual of a link.

    Attributes:
        link: the URDF link name (a pinocchio body frame of the same name).
        shape: "cylinder" (axis along the visual frame's z), "box" or "sphere".
        size: cylinder ``(radius, length)``; box ``(x, y, z)`` full sizes; sphere ``(radius,)`` (m).
        T_link_visual: the visual's origin in the link frame.
    """

    link: str
    shape: str
    size: tuple[float, ...]
    T_link_visual: SE3


def _floats(text: str | None, n: int, what: str) -> FloatArray:
    vals = np.asarray([float(v) for v in (text or " ".join(["0"] * n)).split()], dtype=np.float64)
    if vals.shape != (n,):
        raise ValueError(f"URDF {what}: expected {n} numbers, got {text!r}")
    return vals


def _rpy_matrix(rpy: FloatArray) -> FloatArray:
    """URDF fixed-axis roll-pitch-yaw: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return np.asarray(Rz @ Ry @ Rx, dtype=np.float64)


def read_link_visuals(urdf: Path) -> list[LinkVisual]:
    """The primitive visuals of every link of ``urdf``, in file order.

    Raises:
        ValueError: a malformed origin or size, naming the link.
    """
    root = ET.parse(urdf).getroot()
    out: list[LinkVisual] = []
    for link in root.iter("link"):
        name = link.get("name", "")
        for visual in link.findall("visual"):
            origin = visual.find("origin")
            xyz = _floats(None if origin is None else origin.get("xyz"), 3, f"link {name} origin xyz")
            rpy = _floats(None if origin is None else origin.get("rpy"), 3, f"link {name} origin rpy")
            geometry = visual.find("geometry")
            shape = None if geometry is None else next((g for g in geometry if g.tag in SHAPES), None)
            if shape is None:
                log.debug("link %s: a visual with no primitive shape (mesh?) is not drawn", name)
                continue
            size: tuple[float, ...]
            if shape.tag == "cylinder":
                size = (float(shape.get("radius", "0")), float(shape.get("length", "0")))
            elif shape.tag == "box":
                size = tuple(float(v) for v in _floats(shape.get("size"), 3, f"link {name} box size"))
            else:
                size = (float(shape.get("radius", "0")),)
            T = np.eye(4)
            T[:3, :3] = _rpy_matrix(rpy)
            T[:3, 3] = xyz
            out.append(LinkVisual(name, shape.tag, size, SE3(T)))
    return out
