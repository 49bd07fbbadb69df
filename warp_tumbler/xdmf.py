"""An XDMF file beside a run file, so ParaView (and VisIt) open the HDF5 run without conversion.

XDMF is a small XML file that points into the HDF5 file; nothing is copied. ``write_xdmf`` reads the
run through run_file.RunFile (layout in docs/FORMAT.md) and describes every finished snapshot (the length of
/snapshots/time):

- ``spheres``: a temporal collection, one point cloud per snapshot (Polyvertex topology), with the
  node attributes ``radius`` [m], ``velocity`` [m/s] and ``angular_velocity`` [rad/s];
- ``liquid_midplane`` (only when the run has /snapshots/liquid_velocity_midplane, shape
  (T, ny, nx, 3) with attributes ``origin`` and ``spacing``; see docs/VIEWER.md): one plane of
  ny × nx nodes per snapshot with the node vector ``velocity``.

Written as XDMF 2 (ParaView's "XDMF Reader"; the Xdmf3 readers accept it too), with file names
relative to the XDMF file, so the pair can be moved together. Needs only h5py and the standard
library. simulate writes it once the run file is closed (also after an error or Ctrl-C);
``warp-tumbler view RUN.h5 --xdmf`` writes it again for any run file.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np

from warp_tumbler.run_file import LIQUID_MIDPLANE, RunFile, RunFileError

XDMF_SUFFIX = ".xdmf"
PARTICLE_ATTRIBUTES = (("velocity", "Vector"), ("angular_velocity", "Vector"))


class XdmfError(RunFileError):
    """A run file the XDMF cannot describe (missing, not a run file, damaged, or a liquid slice without
    its geometry)."""


def xdmf_path_for(run_path: str | Path) -> Path:
    """The XDMF file that belongs beside a run file: same name, suffix .xdmf."""
    return Path(run_path).with_suffix(XDMF_SUFFIX)


def write_xdmf(run_path: str | Path, xdmf_path: str | Path | None = None) -> Path:
    """Describe the run file's finished snapshots in an XDMF file (default: beside it); returns its path.

    The file is replaced atomically, so a reader never sees half of it.
    """
    run_path = Path(run_path)
    xdmf_path = xdmf_path_for(run_path) if xdmf_path is None else Path(xdmf_path)
    reference = os.path.relpath(run_path.resolve(), xdmf_path.resolve().parent)
    try:
        with RunFile(run_path) as run:
            root = build_xdmf(run, reference)
    except XdmfError:
        raise
    except RunFileError as e:
        raise XdmfError(str(e)) from None
    ET.indent(root, space=" ")
    text = '<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n' + ET.tostring(root, encoding="unicode") + "\n"
    partial = xdmf_path.with_name(xdmf_path.name + ".partial")
    partial.write_text(text, encoding="utf-8")
    os.replace(partial, xdmf_path)
    return xdmf_path


def build_xdmf(run: RunFile, reference: str) -> ET.Element:
    """The XDMF tree of an open run file; `reference` is the run file's name as the XDMF should cite it."""
    count = run.snapshot_count
    times = run.snapshots("time")["time"]
    radius = run.dataset("particles/radius")
    position = run.dataset("snapshots/position")
    root = ET.Element("Xdmf", Version="2.0")
    domain = ET.SubElement(root, "Domain")
    ET.SubElement(domain, "Information", Name="source",
                  Value=f"warp-tumbler run file {reference} ({run.attrs.get('status', 'unknown')}, {count} snapshots)")
    spheres = ET.SubElement(domain, "Grid", Name="spheres", GridType="Collection", CollectionType="Temporal")
    attributes = [(name, kind, run.dataset(f"snapshots/{name}")) for name, kind in PARTICLE_ATTRIBUTES
                  if f"snapshots/{name}" in run]
    for k in range(count):
        grid = _timed_grid(spheres, f"spheres_{k:06d}", times[k])
        n = position.shape[1]
        ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n), NodesPerElement="1")
        geometry = ET.SubElement(grid, "Geometry", GeometryType="XYZ")
        _snapshot_slab(geometry, position, k, reference)
        _data_item(_attribute(grid, "radius", "Scalar"), radius, reference)
        if "particles/member" in run:  # an ensemble: its drums overlap in space; threshold on this
            _data_item(_attribute(grid, "member", "Scalar"), run.dataset("particles/member"), reference)
        for name, kind, data in attributes:
            _snapshot_slab(_attribute(grid, name, kind), data, k, reference)
    if LIQUID_MIDPLANE in run:
        _liquid_grids(domain, run, times, reference)
    return root


def _liquid_grids(domain: ET.Element, run: RunFile, times: np.ndarray, reference: str) -> None:
    """One plane of cell-centre nodes per snapshot: 3DCoRectMesh of 1 × ny × nx nodes (z, y, x order)."""
    origin, spacing = run.midplane_geometry()
    velocity = run.dataset(LIQUID_MIDPLANE)
    ny, nx = velocity.shape[1:3]
    liquid = ET.SubElement(domain, "Grid", Name="liquid_midplane", GridType="Collection", CollectionType="Temporal")
    for k in range(min(times.shape[0], velocity.shape[0])):
        grid = _timed_grid(liquid, f"liquid_midplane_{k:06d}", times[k])
        ET.SubElement(grid, "Topology", TopologyType="3DCoRectMesh", Dimensions=f"1 {ny} {nx}")
        geometry = ET.SubElement(grid, "Geometry", GeometryType="ORIGIN_DXDYDZ")
        _xml_item(geometry, origin[::-1])  # XDMF lists the slowest axis first: (z, y, x)
        _xml_item(geometry, np.full(3, spacing))
        _snapshot_slab(_attribute(grid, "velocity", "Vector"), velocity, k, reference)


def _timed_grid(collection: ET.Element, name: str, time: float) -> ET.Element:
    grid = ET.SubElement(collection, "Grid", Name=name, GridType="Uniform")
    ET.SubElement(grid, "Time", Value=repr(float(time)))
    return grid


def _attribute(grid: ET.Element, name: str, kind: str) -> ET.Element:
    return ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center="Node")


def _number_type(dtype: np.dtype) -> dict:
    kind = {"f": "Float", "i": "Int", "u": "UInt"}.get(dtype.kind)
    if kind is None:
        raise XdmfError(f"dtype {dtype} has no XDMF number type")
    return {"NumberType": kind, "Precision": str(dtype.itemsize)}


def _data_item(parent: ET.Element, data: h5py.Dataset, reference: str) -> None:
    """The whole dataset."""
    item = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, data.shape)), Format="HDF",
                         **_number_type(data.dtype))
    item.text = f"{reference}:{data.name}"


def _snapshot_slab(parent: ET.Element, data: h5py.Dataset, k: int, reference: str) -> None:
    """Snapshot k of a (T, ...) dataset: a hyperslab of one entry along the first axis."""
    rank = data.ndim
    count = (1, *data.shape[1:])
    slab = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Dimensions=" ".join(map(str, count)),
                         Type="HyperSlab")
    selection = ET.SubElement(slab, "DataItem", Dimensions=f"3 {rank}", Format="XML")
    selection.text = " ".join(map(str, [k] + [0] * (rank - 1) + [1] * rank + list(count)))
    _data_item(slab, data, reference)


def _xml_item(parent: ET.Element, values: np.ndarray) -> None:
    item = ET.SubElement(parent, "DataItem", Dimensions=str(len(values)), NumberType="Float", Precision="8",
                         Format="XML")
    item.text = " ".join(repr(float(v)) for v in values)
