"""Synthetic snapshots whose answers are known, for testing the analysis (and for checking it by hand).

All in the run file's frame (drum axis along z through the origin, gravity along −y), SI units.
Centres may overlap one another or the wall where a test wants an exact flow: the analysis looks
only at centres, volumes and velocities.
"""

from __future__ import annotations

import numpy as np


def crystal_bed(*, drum_radius: float, drum_width: float, diameter: float, bed_angle: float,
                surface_height: float = 0.0, jitter: float = 0.05, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) [m] centres of a packed bed whose free surface is a crystal face: exactly planar.

    Each axial layer is a triangular lattice of touching spheres (spacing d, rows √3/2 d apart) with
    its rows parallel to the plane of angle `bed_angle` [rad] (rising towards +x), the top row's
    centres r below the plane at `surface_height` [m] (so the sphere tops touch it), shifted at
    random along the rows and jittered by `jitter` d; centres stay r inside the cylinder. Axial
    layers sit d apart from z = r (solid fraction ≈ 0.5 in the seed's drum, 3 layers).
    """
    r = 0.5 * diameter
    row_gap = 0.5 * np.sqrt(3.0) * diameter
    tangent = np.array([np.cos(bed_angle), np.sin(bed_angle)])
    normal = np.array([-np.sin(bed_angle), np.cos(bed_angle)])
    layer_z = r + diameter * np.arange(int(np.floor((drum_width - diameter) / diameter)) + 1)
    row = np.arange(int(np.ceil(2.0 * drum_radius / row_gap)) + 1)
    column = np.arange(-int(np.ceil(drum_radius / diameter)) - 1, int(np.ceil(drum_radius / diameter)) + 2)
    centres = []
    for z in layer_z:
        shift = rng.uniform(0.0, diameter)
        along = (column[None, :] + 0.5 * (row[:, None] % 2)) * diameter + shift
        height = surface_height - r - row[:, None] * row_gap + 0.0 * along
        xy = along.reshape(-1, 1) * tangent + height.reshape(-1, 1) * normal
        xy += rng.normal(0.0, jitter * diameter, xy.shape)
        keep = np.hypot(xy[:, 0], xy[:, 1]) <= drum_radius - r
        centres.append(np.column_stack([xy[keep], np.full(keep.sum(), z)]))
    return np.concatenate(centres)


def random_bed(*, drum_radius: float, drum_width: float, diameter: float, bed_angle: float,
               surface_height: float = 0.0, closest_approach: float = 0.88, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) [m] centres of a random bed with a planar free surface.

    Random sequential addition: centres drawn uniformly, each kept if no kept centre is nearer than
    `closest_approach` d, until 2000 draws in a row fail (near saturation: solid fraction of the
    d-spheres ≈ 0.38/0.88³ ≈ 0.55, a loose random packing with no crystal faces). Centres stay r
    inside the cylinder and the end plates and below the plane of angle `bed_angle` [rad] (rising
    towards +x) at `surface_height` − r [m] above the axis along its normal.
    """
    r, gap = 0.5 * diameter, closest_approach * diameter
    normal = np.array([-np.sin(bed_angle), np.cos(bed_angle)])
    kept = np.empty((0, 3))
    failures = 0
    while failures < 2000:
        draws = np.column_stack([rng.uniform(-drum_radius + r, drum_radius - r, (4096, 2)),
                                 rng.uniform(r, drum_width - r, 4096)])
        inside = (np.hypot(draws[:, 0], draws[:, 1]) <= drum_radius - r) & (draws[:, :2] @ normal <= surface_height - r)
        for point in draws[inside]:
            if kept.shape[0] and np.min(np.sum((kept - point) ** 2, axis=1)) < gap * gap:
                failures += 1
                if failures >= 2000:
                    break
            else:
                kept = np.vstack([kept, point])
                failures = 0
    return kept


def rotate_about_axis(points: np.ndarray, angle) -> np.ndarray:
    """Points (..., 3) turned by `angle` [rad] about +z; angle broadcasts against points.shape[:-1]."""
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return np.stack(np.broadcast_arrays(c * x - s * y, s * x + c * y, z + 0.0 * c), axis=-1)


def rigid_rotation(centres: np.ndarray, *, angular_velocity: float, time: np.ndarray):
    """(position, velocity), each (T, N, 3): the bed `centres` turning rigidly with the drum at Ω [rad/s]."""
    position = rotate_about_axis(centres[None, :, :], angular_velocity * time[:, None])
    velocity = np.zeros_like(position)
    velocity[..., 0] = -angular_velocity * position[..., 1]  # Ω ẑ × r
    velocity[..., 1] = angular_velocity * position[..., 0]
    return position, velocity


def uniform_bed(*, count: int, drum_radius: float, drum_width: float, bed_angle: float, surface_height: float,
                rng: np.random.Generator) -> np.ndarray:
    """(count, 3) [m] centres spread uniformly over the drum's circle below a plane (no packing).

    Used where a test wants a solid fraction that is the same everywhere up to the wall and the
    surface, so that fluxes have exact answers.
    """
    normal = np.array([-np.sin(bed_angle), np.cos(bed_angle)])
    kept = np.zeros((0, 2))
    while kept.shape[0] < count:
        xy = rng.uniform(-drum_radius, drum_radius, (2 * count, 2))
        xy = xy[(np.hypot(xy[:, 0], xy[:, 1]) <= drum_radius) & (xy @ normal <= surface_height)]
        kept = np.concatenate([kept, xy])
    kept = kept[:count]
    return np.column_stack([kept, rng.uniform(0.0, drum_width, count)])


def bed_frame_velocity(position: np.ndarray, *, bed_angle: float, streamwise) -> np.ndarray:
    """(…, N, 3) [m/s] velocities along the bed, downhill speed `streamwise(along, height)` [m/s].

    along, height are the bed-aligned coordinates of frame.py for the plane of angle `bed_angle`
    (rising towards +x, a drum turning counter-clockwise).
    """
    tangent = np.array([np.cos(bed_angle), np.sin(bed_angle)])
    normal = np.array([-np.sin(bed_angle), np.cos(bed_angle)])
    along, height = position[..., :2] @ tangent, position[..., :2] @ normal
    speed = streamwise(along, height)
    velocity = np.zeros(position.shape)
    velocity[..., :2] = -speed[..., None] * tangent
    return velocity


def sawtooth_angles(*, snapshot_interval: float, angular_velocity: float, static_angles, dynamic_angles,
                    fall_snapshots: int):
    """(bed angle series [rad], peak indices, trough indices) of an intermittently avalanching bed.

    Starting at dynamic_angles[0], the bed turns rigidly (rising Ω·snapshot_interval per snapshot)
    up to each static angle [rad], then falls linearly to the next dynamic angle over
    `fall_snapshots` snapshots; after the last avalanche it rises again for half the last rise, so
    that every peak and trough is confirmed. Needs len(dynamic_angles) == len(static_angles) + 1.
    """
    if len(dynamic_angles) != len(static_angles) + 1:
        raise ValueError("want one more dynamic angle than static angles")
    rise_per_snapshot = angular_velocity * snapshot_interval
    series, peaks, troughs = [float(dynamic_angles[0])], [], []
    for static, dynamic in zip(static_angles, dynamic_angles[1:]):
        steps = max(1, int(round((static - series[-1]) / rise_per_snapshot)))
        series.extend(np.linspace(series[-1], static, steps + 1)[1:])
        peaks.append(len(series) - 1)
        series.extend(np.linspace(static, dynamic, fall_snapshots + 1)[1:])
        troughs.append(len(series) - 1)
    tail = max(2, steps // 2)
    series.extend(series[-1] + rise_per_snapshot * np.arange(1, tail + 1))
    return np.array(series), np.array(peaks), np.array(troughs)
