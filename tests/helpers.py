"""Shared test metrics and builders, written independently of the code under test.

Rotation error in degrees and camera-centre error in metres, computed the plain way
(``arccos`` of the trace, ``-R^T t``), so that tests of the library's own metric code
do not check it against itself.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotation_error_deg(R_a, R_b) -> np.ndarray:
    """Angle (...,) degrees of ``R_a^T R_b`` by ``arccos((tr - 1) / 2)``."""
    R = np.swapaxes(np.asarray(R_a, float), -1, -2) @ np.asarray(R_b, float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def center_error_m(R_a, t_a, R_b, t_b) -> np.ndarray:
    """Distance (...,) metres between the camera centres ``-R^T t`` of two world->camera poses."""
    ca = -np.einsum("...ji,...j->...i", np.asarray(R_a, float), np.asarray(t_a, float))
    cb = -np.einsum("...ji,...j->...i", np.asarray(R_b, float), np.asarray(t_b, float))
    return np.linalg.norm(ca - cb, axis=-1)


def rot(axis: str, deg: float) -> np.ndarray:
    """A 3x3 rotation about a named axis ("x", "y", "z" or a sequence like "zx"), degrees."""
    return Rotation.from_euler(axis, np.atleast_1d(deg) if len(axis) > 1 else deg, degrees=True).as_matrix()


def rotvec(axis: str, deg: float) -> np.ndarray:
    """Axis-angle (3,) radians of a rotation about a coordinate axis by ``deg`` degrees."""
    v = np.zeros(3)
    v["xyz".index(axis)] = np.radians(deg)
    return v


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` uniformly random rotation matrices (n, 3, 3) from a seeded generator."""
    return Rotation.random(n, random_state=rng).as_matrix()
