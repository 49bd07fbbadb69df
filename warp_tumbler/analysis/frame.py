"""The drum's cross-section in one canonical frame, and the bed-aligned coordinates built on it.

Canonical frame: the (x, y) plane normal to the drum axis, rotated so that gravity points along −y,
and mirrored (x → −x) when the drum turns clockwise, so that every later step sees a drum turning
counter-clockwise (Ω ≥ 0). In that frame the wall velocity Ω ẑ × r is +x at the bottom and +y on
the +x side: the wall carries the bed up on the +x side, so the free surface rises towards +x and
the bed angle β (of the surface above the horizontal) is positive.

Bed-aligned coordinates for a bed angle β (all [m], [m/s]):
- uphill tangent t = (cos β, sin β), upward normal n = (−sin β, cos β);
- ``along`` = r·t (position along the surface, uphill positive), ``height`` = r·n (height above the
  drum axis, normal to the bed);
- streamwise velocity = −v·t (downhill positive, the direction the flowing layer moves).
With these signs rigid rotation has streamwise velocity Ω·height: the bed below the axis moves
uphill (negative), and the profile of a steadily rotating drum crosses zero at the layer's base.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class DrumPlane:
    """Particle centres and velocities in the canonical frame (gravity −y, drum counter-clockwise)."""

    position: np.ndarray
    """(T, N, 2) float64 [m]: centres projected on the cross-section, drum axis at the origin."""
    velocity: np.ndarray
    """(T, N, 2) float64 [m/s]: in-plane velocities."""
    rotation_sign: int
    """+1 if the run's drum turns counter-clockwise about +z (Ω ≥ 0), −1 if it was mirrored."""


def to_drum_plane(position: np.ndarray, velocity: np.ndarray, *, gravity, angular_velocity: float) -> DrumPlane:
    """Project (T, N, 3) centres [m] and velocities [m/s] onto the canonical cross-section frame.

    gravity: (3,) [m/s²]; only its in-plane part sets "down" (a tilted drum's axial part is ignored).
    angular_velocity: the drum's Ω about +z [rad/s]; Ω < 0 is mirrored into Ω > 0.
    """
    gravity = np.asarray(gravity, dtype=np.float64)
    g_in_plane = float(np.hypot(gravity[0], gravity[1]))
    if g_in_plane == 0.0:
        raise ValueError(f"gravity {tuple(gravity)} has no component normal to the drum axis: no 'down'")
    # rotate so that gravity lies along -y
    turn = -0.5 * np.pi - np.arctan2(gravity[1], gravity[0])
    c, s = np.cos(turn), np.sin(turn)
    rotation = np.array([[c, -s], [s, c]])
    xy = np.asarray(position, dtype=np.float64)[..., :2] @ rotation.T
    vxy = np.asarray(velocity, dtype=np.float64)[..., :2] @ rotation.T
    sign = -1 if angular_velocity < 0.0 else 1
    if sign < 0:  # mirror x: a clockwise drum becomes a counter-clockwise one, gravity unchanged
        xy[..., 0] *= -1.0
        vxy[..., 0] *= -1.0
    return DrumPlane(position=xy, velocity=vxy, rotation_sign=sign)


def bed_coordinates(xy: np.ndarray, bed_angle) -> tuple[np.ndarray, np.ndarray]:
    """(along, height) [m] of points xy (..., N, 2) for bed angle(s) [rad] of shape (...)."""
    c = np.cos(bed_angle)[..., None]
    s = np.sin(bed_angle)[..., None]
    along = xy[..., 0] * c + xy[..., 1] * s
    height = -xy[..., 0] * s + xy[..., 1] * c
    return along, height


def streamwise_velocity(vxy: np.ndarray, bed_angle) -> np.ndarray:
    """Downhill velocity component [m/s] of vxy (..., N, 2) for bed angle(s) [rad] of shape (...)."""
    return -(vxy[..., 0] * np.cos(bed_angle)[..., None] + vxy[..., 1] * np.sin(bed_angle)[..., None])
