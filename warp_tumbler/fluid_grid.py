"""The liquid's staggered (MAC) grid: the box of cells (`FluidGrid`) and a field on its three face
families (`FaceField`). The grid convention (where u, v, w, p live; walls) is written once in
``kernels/grid.py``; this is its host side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.kernels import grid as gk

__all__ = ["FluidGrid", "FaceField"]


@dataclass(frozen=True, kw_only=True)
class FluidGrid:
    """A box of ``shape`` cubic cells of edge ``spacing``; all six faces are walls."""

    shape: tuple[int, int, int]
    """Cells along x, y, z."""
    spacing: float
    """Cell edge h [m]."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Minimum corner of the box [m]. The end plates are the planes z = origin[2] and z = origin[2] + nz h."""

    def __post_init__(self):
        if len(self.shape) != 3 or any(int(n) != n or n < 1 for n in self.shape):
            raise ValueError(f"FluidGrid.shape must be three positive integers, got {self.shape}")
        if not self.spacing > 0.0:
            raise ValueError(f"FluidGrid.spacing must be > 0 m, got {self.spacing}")
        if len(self.origin) != 3:
            raise ValueError(f"FluidGrid.origin must have three coordinates, got {self.origin}")
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "origin", tuple(float(x) for x in self.origin))

    @classmethod
    def for_drum(cls, *, diameter: float, width: float, cells_across_width: int, margin_cells: int = 3) -> FluidGrid:
        """The drum's bounding box: h = width / cells_across_width, so both end plates (z = 0 and
        z = width) lie on grid planes; x and y span the diameter plus ``margin_cells`` on each side,
        centred on the drum axis x = y = 0. diameter, width [m]."""
        h = width / cells_across_width
        n_xy = math.ceil(diameter / h - 1e-9) + 2 * margin_cells
        return cls(shape=(n_xy, n_xy, cells_across_width), spacing=h, origin=(-0.5 * n_xy * h, -0.5 * n_xy * h, 0.0))

    @property
    def cell_count(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def extent(self) -> tuple[float, float, float]:
        """Box edge lengths [m]."""
        return tuple(n * self.spacing for n in self.shape)

    def face_shape(self, axis: int) -> tuple[int, int, int]:
        """Array shape of the velocity component ``axis`` (one more face than cells along ``axis``)."""
        return tuple(n + (1 if a == axis else 0) for a, n in enumerate(self.shape))

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, z of every cell centre [m], each of shape ``shape`` (float64, host; for set-up and tests)."""
        axes = [self.origin[a] + self.spacing * (np.arange(n) + 0.5) for a, n in enumerate(self.shape)]
        return tuple(np.meshgrid(*axes, indexing="ij"))

    def face_centres(self, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, z of every face of component ``axis`` [m], each of shape ``face_shape(axis)`` (host)."""
        axes = []
        for a, n in enumerate(self.shape):
            if a == axis:
                axes.append(self.origin[a] + self.spacing * np.arange(n + 1))
            else:
                axes.append(self.origin[a] + self.spacing * (np.arange(n) + 0.5))
        return tuple(np.meshgrid(*axes, indexing="ij"))

    def device_struct(self) -> gk.Grid:
        g = gk.Grid()
        g.shape = wp.vec3i(*self.shape)
        g.spacing = float(self.spacing)
        g.origin = wp.vec3(*self.origin)
        return g


@dataclass(kw_only=True)
class FaceField:
    """A field on the three face families of the MAC grid (float32, one array per component)."""

    x: wp.array
    """On x-faces, shape (nx+1, ny, nz)."""
    y: wp.array
    """On y-faces, shape (nx, ny+1, nz)."""
    z: wp.array
    """On z-faces, shape (nx, ny, nz+1)."""

    @classmethod
    def zeros(cls, grid: FluidGrid, *, device=None) -> FaceField:
        return cls(**{name: wp.zeros(grid.face_shape(a), dtype=wp.float32, device=device) for a, name in enumerate("xyz")})

    @property
    def components(self) -> tuple[wp.array, wp.array, wp.array]:
        return (self.x, self.y, self.z)

    def assign(self, other: FaceField | tuple) -> None:
        """Copy from another FaceField or from three host arrays (x, y, z components)."""
        sources = other.components if isinstance(other, FaceField) else other
        for dst, src in zip(self.components, sources):
            dst.assign(src)

    def numpy(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(c.numpy() for c in self.components)
