"""Initial placement of the spheres: a jittered lattice filled from the bottom of the drum, or the
centres (and velocities) of a file ([fill] from_file: a CSV, or a snapshot of a run file).

Sites lie on stacked triangular layers (alternate layers shifted, as in hcp) inside the drum with a
gap from every wall. The lowest `count` sites are kept and each is moved by a random offset of at
most `jitter` diameters inside a ball, so no two spheres overlap as long as
2 jitter < lattice_spacing - 1 (checked). The same seed gives the same fill.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from warp_tumbler.config import ConfigError


def lattice_sites(*, diameter: float, drum_radius: float, drum_width: float, lattice_spacing: float,
                  jitter: float) -> np.ndarray:
    """Every site of the fill lattice in the drum, shape (M, 3) [m] (lattice_spacing, jitter in d)."""
    a = lattice_spacing * diameter
    r = 0.5 * diameter
    clearance = r + jitter * diameter + 1e-3 * diameter  # centre-to-wall distance a site keeps
    z_span = drum_width - 2.0 * clearance
    if z_span < 0.0:
        raise ConfigError(f"[drum] width = {drum_width!r}: too narrow for spheres of {diameter!r} m with the fill's jitter")
    z_layers = int(math.floor(z_span / a)) + 1
    z_values = clearance + 0.5 * (z_span - (z_layers - 1) * a) + a * np.arange(z_layers)

    rho_max = drum_radius - clearance
    row = a * math.sqrt(3.0) / 2.0
    n_x = int(math.ceil(rho_max / a)) + 2
    n_y = int(math.ceil(rho_max / row)) + 2
    ix, iy = np.meshgrid(np.arange(-n_x, n_x + 1), np.arange(-n_y, n_y + 1), indexing="ij")
    sites = []
    for layer, z in enumerate(z_values):
        shift_x = 0.5 * a * (layer % 2)
        shift_y = row / 3.0 * (layer % 2)
        x = a * (ix + 0.5 * (iy % 2)) + shift_x
        y = row * iy + shift_y
        inside = np.hypot(x, y) <= rho_max
        sites.append(np.stack([x[inside], y[inside], np.full(inside.sum(), z)], axis=1))
    return np.concatenate(sites)


def _closer_lattice(count, diameter, drum_radius, drum_width, lattice_spacing, jitter) -> str:
    """What to change when the lattice is too small: a closer spacing if the closest one [fill]
    jitter allows (1 + 2 jitter, or 1.0 without jitter; lattice_spacing must stay above it) holds
    `count`, else fewer spheres or a larger drum."""
    closest = 1.0 + 2.0 * jitter
    held = len(lattice_sites(diameter=diameter, drum_radius=drum_radius, drum_width=drum_width,
                             lattice_spacing=closest * (1.0 + 1e-6), jitter=jitter))
    bound = f"just above 1 + 2 jitter = {closest:.4g}" if jitter > 0.0 else "1.0"
    if held >= count and closest < lattice_spacing:
        return f"lower [fill] lattice_spacing (at {bound} it holds {held})"
    return (f"the closest spacing [fill] jitter = {jitter!r} allows ({bound}) holds {held}: use fewer spheres or a "
            "larger drum")


def lattice_fill(
    *,
    count: int,
    diameter: float,
    drum_radius: float,
    drum_width: float,
    lattice_spacing: float,
    jitter: float,
    seed: int,
    gravity=(0.0, -9.81, 0.0),
) -> np.ndarray:
    """Centres of `count` non-overlapping spheres low in the drum, shape (count, 3) [m].

    lattice_spacing and jitter are in sphere diameters.
    """
    if jitter > 0.0 and 2.0 * jitter >= lattice_spacing - 1.0:
        raise ConfigError(
            f"[fill] jitter = {jitter!r}: must be below (lattice_spacing - 1)/2 = "
            f"{(lattice_spacing - 1.0) / 2.0:.4g} so that jittered spheres cannot overlap")
    sites = lattice_sites(diameter=diameter, drum_radius=drum_radius, drum_width=drum_width,
                          lattice_spacing=lattice_spacing, jitter=jitter)
    if len(sites) < count:
        raise ConfigError(f"[particles] count = {count}: the fill lattice holds only {len(sites)} spheres in this "
                          f"drum at [fill] lattice_spacing = {lattice_spacing!r}; "
                          + _closer_lattice(count, diameter, drum_radius, drum_width, lattice_spacing, jitter))
    # lowest first along gravity (-y when there is none); ties broken by x, y, z so the order is
    # fully determined
    g = np.asarray(gravity, dtype=float)
    down = g / np.linalg.norm(g) if np.linalg.norm(g) > 0.0 else np.array([0.0, -1.0, 0.0])
    height = -np.round(sites @ down, 9)
    order = np.lexsort((sites[:, 2], sites[:, 1], sites[:, 0], height))
    chosen = sites[order[:count]]

    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    distance = jitter * diameter * rng.random(count) ** (1.0 / 3.0)  # uniform in the ball
    return chosen + direction * distance[:, None]


CSV_COLUMNS = (("x", "y", "z"), ("x", "y", "z", "vx", "vy", "vz"))


@dataclass(frozen=True, kw_only=True)
class FileStart:
    """Sphere centres [m] (N, 3) and velocities [m/s] (N, 3) or None, read from [fill] from_file."""

    position: np.ndarray
    velocity: np.ndarray | None
    record: dict
    """What /scene records of it: start_from (the file), and for a run file start_snapshot and start_time [s]."""


def start_from_file(*, path: str, snapshot: int, count: int) -> FileStart:
    """Read the start of `count` spheres from a CSV or a run file's snapshot (`snapshot`, negative
    from the end); ConfigError naming [fill] from_file (or from_snapshot) for a missing or unreadable
    file, the wrong columns or number of spheres, or values that are not finite."""
    from warp_tumbler.run_file import has_hdf5_signature

    label = f"[fill] from_file = {path!r}"
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"{label}: {'is a folder' if file.is_dir() else 'no such file'}")
    if has_hdf5_signature(file):
        start = _start_from_run(file, snapshot, label)
    else:
        if snapshot != -1:
            raise ConfigError(f"[fill] from_snapshot = {snapshot}: only for a run file; {path!r} is a CSV")
        start = _start_from_csv(file, label)
    found = start.position.shape[0]
    if found != count:
        raise ConfigError(f"{label}: holds {found} spheres, [particles] count = {count}")
    for name, values in (("centre", start.position), ("velocity", start.velocity)):
        if values is not None and not np.isfinite(values).all():
            i = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
            raise ConfigError(f"{label}: sphere {i} has a {name} that is not finite ({values[i].tolist()})")
    return start


def _start_from_csv(file: Path, label: str) -> FileStart:
    try:
        with open(file, encoding="utf-8") as f:
            header = f.readline()
            names = tuple(c.strip().lower() for c in header.split(","))
            if names not in CSV_COLUMNS:
                raise ConfigError(f"{label}: the header line is {header.strip()!r}; want "
                                  + " or ".join(",".join(c) for c in CSV_COLUMNS))
            rows = [line for line in f if line.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{label}: cannot read ({getattr(e, 'strerror', None) or e})") from None
    table = np.empty((len(rows), len(names)))
    for k, line in enumerate(rows):
        values = line.split(",")
        if len(values) != len(names):
            raise ConfigError(f"{label}: row {k + 1} has {len(values)} columns, the header names {len(names)} "
                              f"({','.join(names)})")
        try:
            table[k] = [float(v) for v in values]
        except ValueError:
            raise ConfigError(f"{label}: row {k + 1} is not {len(names)} numbers: {line.strip()!r}") from None
    return FileStart(position=table[:, :3], velocity=table[:, 3:] if len(names) == 6 else None,
                     record={"start_from": str(file)})


def _start_from_run(file: Path, snapshot: int, label: str) -> FileStart:
    from warp_tumbler.run_file import RunFile, RunFileError

    try:
        with RunFile(file) as run:
            count = run.snapshot_count
            index = snapshot + count if snapshot < 0 else snapshot
            if not 0 <= index < count:
                raise ConfigError(f"[fill] from_snapshot = {snapshot}: {file} holds {count} finished snapshots "
                                  f"(0 to {count - 1}, or -{count} to -1)" if count else
                                  f"{label}: holds no finished snapshot")
            row = run.snapshot(index, ("position", "velocity"))
    except RunFileError as e:
        raise ConfigError(f"{label}: {e}") from None
    if "position" not in row:
        raise ConfigError(f"{label}: not a warp-tumbler run file (no /snapshots/position)")
    velocity = row.get("velocity")
    return FileStart(position=np.asarray(row["position"], dtype=np.float64),
                     velocity=None if velocity is None else np.asarray(velocity, dtype=np.float64),
                     record={"start_from": str(file), "start_snapshot": np.int64(index), "start_time": row["time"]})
