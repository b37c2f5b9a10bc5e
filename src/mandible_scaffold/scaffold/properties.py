"""Scaffold properties as a tissue engineer judges them: pores, struts, interconnectivity, specific
surface, stiffness and permeability, each with its value, unit, method and target band.

Two sources, chosen per property:

* **the meshes as printed** (exact, whole part): porosity ``(V_p - V_s) / V_p`` and specific
  surface ``A_s / V_s`` from the triangle sums of ``scaffold.stl`` and ``prosthesis.stl``;
* **a voxelisation** of representative regions (:func:`analysis_regions`): local thickness of solid
  (struts) and pore (channels) by porespy's maximal-inscribed-sphere filter, the share of pore space
  connected to the outside, the intrusion curve (the largest sphere that reaches each pore from
  outside, as in mercury porosimetry) and the pore volume a powder grain cannot leave.

The lattice enters as a :class:`LatticeGeometry` (:func:`lattice_geometry`): its cell (spacing t, or a
TPMS period), its thinnest designed feature and, for a TPMS, its unit cell measured on the solved
cell's mesh (:func:`tpms_cell_features`); a TPMS gets no Cartesian nominal values or channel
estimate, and its stiffness is the stated n = 2 bound, not a fit (docs/tpms.md).

Voxel size (:func:`voxel_size_mm`): the thinnest designed feature (Cartesian ``min(2r, t - 2r)``; TPMS
the thinner median local thickness of wall and channel of the unit cell), over
:data:`mandible_scaffold.tolerances.PROPERTY_VOXELS_PER_FEATURE` voxels (6: a local-thickness
diameter is quantised to about one voxel, i.e. +-17 % of the thinnest feature, 3-8 % of the
channel at r 1, t 3). It is coarsened, never refined, to hold a region to
``PROPERTY_REGION_MAX_VOXELS``. A part larger than a cube of ``PROPERTY_REGION_CELLS`` cells is
measured on one such cube from its surface (nearest to the centre of mass) inward: a cell of
outside, the boundary cells (where the cut lattice leaves thin slivers) and interior cells. So a
fine lattice (r 0.2, t 0.6) is measured on a 4.2 mm cube, not the whole part: the distributions
are of that region, said so in ``regions``.

Known answers (tests/test_properties.py, errors there): a slab (local thickness = its thickness), a
straight channel (pore diameter 2r, Kozeny-Carman with K = 2 = Hagen-Poiseuille), the infinite
lattice of round channels: porosity ``(3 pi r^2 t - 8 sqrt2 r^3) / t^3`` and pore-solid surface per
cell ``6 pi r t - 24 sqrt2 r^2`` (:func:`lattice_surface_per_cell`).

Lengths mm, areas mm^2, volumes mm^3, voxel arrays indexed ``[i, j, k]`` along LPS x, y, z.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import InputError


# --------------------------------------------------------------------------- exact lattice answers


def lattice_surface_per_cell(r: float, t: float) -> float:
    """Pore-solid interface area of one ``t^3`` cell of the infinite lattice of round channels, mm^2.

    A channel's lateral area per cell is ``2 pi r t``; the part of it inside a crossing channel is
    ``2 r^2 int |cos| = 8 r^2`` (twice, one per crossing family), inside both ``8 r^2 (2 - sqrt2)``, so
    each family keeps ``2 pi r t - 8 sqrt2 r^2``: ``S = 6 pi r t - 24 sqrt2 r^2``, which is also
    d/dr of the exact pore volume ``3 pi r^2 t - 8 sqrt2 r^3`` (the union grows by its surface).
    Valid for 2r <= t. 22.61 mm^2 at r 1, t 3.
    """
    return 6 * math.pi * r * t - 24 * math.sqrt(2) * r * r


def lattice_specific_surface(r: float, t: float) -> dict:
    """Exact specific surface of the infinite lattice: per solid volume (BS/BV) and per total
    volume (BS/TV), mm^-1."""
    s = lattice_surface_per_cell(r, t)
    solid = t ** 3 - (3 * math.pi * r * r * t - 8 * math.sqrt(2) * r ** 3)
    return {"per_solid_mm-1": s / solid, "per_total_mm-1": s / t ** 3}


# --------------------------------------------------------------------------- mesh sums


_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])


def load_triangles(path) -> np.ndarray:
    """Triangles ``(m, 3, 3)`` float32 mm of an STL file as stored (no vertex welding: all the
    properties need). A binary STL is mapped as its 50-byte records, one array and no copies (a
    fine scaffold's 5.8 M triangles: 0.3 GB, where a loaded mesh takes 2-3 GB); ASCII STL and other
    formats go through trimesh."""
    import trimesh

    path = str(path)
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head = fh.read(84)
        n = int(np.frombuffer(head[80:84], dtype="<u4")[0]) if len(head) == 84 else -1
        if n > 0 and size == 84 + 50 * n:
            return np.fromfile(path, dtype=_STL_RECORD, offset=84, count=n)["v"]
        m = trimesh.load(path, force="mesh", process=False)
        tri = np.asarray(m.triangles, dtype=np.float32)
    except Exception as exc:  # noqa: BLE001 - any reader failure is the same bad input to the user
        raise InputError(f"{path}: not a readable mesh file ({exc}); re-run the stage that wrote it") from exc
    if len(tri) == 0:
        raise InputError(f"{path}: no triangles in the mesh file")
    return tri


def mesh_area_volume(triangles: np.ndarray, chunk: int = 1_000_000) -> tuple[float, float]:
    """Surface area (mm^2) and enclosed volume (mm^3, divergence theorem) of a closed triangle mesh
    given as triangles ``(m, 3, 3)``; float64 sums in chunks."""
    area = volume = 0.0
    for a in range(0, len(triangles), chunk):
        v = np.asarray(triangles[a:a + chunk], dtype=np.float64)
        cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        area += 0.5 * float(np.linalg.norm(cross, axis=1).sum())
        volume += float(np.einsum("ij,ij->", v[:, 0], cross)) / 6.0
    return area, volume


# --------------------------------------------------------------------------- voxelisation


@dataclass(frozen=True)
class Grid:
    """A voxel grid: voxel ``[i, j, k]`` has its centre at ``origin + (i, j, k) * h + h / 2`` (mm)."""

    origin: np.ndarray
    h: float
    shape: tuple[int, int, int]

    def centre(self, ijk) -> np.ndarray:
        return self.origin + (np.asarray(ijk, dtype=float) + 0.5) * self.h


def voxelize(triangles: np.ndarray, grid: Grid) -> np.ndarray:
    """Inside test of a closed mesh (triangles ``(m, 3, 3)``) at the voxel centres of ``grid`` by ray
    parity along +z.

    Every column of voxel centres is a ray; each triangle whose xy-projection holds the column adds
    a crossing at its height, and a voxel is inside when an odd number of crossings lie below it
    (a cumulative sum of crossing counts along z). Triangles below the grid count too. The rays are
    offset by 1e-4 voxel, so they miss the mesh's edges and vertices, which the lattice puts on
    round coordinates. O(triangles + voxels); bool ``grid.shape``.
    """
    nx, ny, nz = grid.shape
    h = float(grid.h)
    ox, oy, oz = (float(c) for c in grid.origin)
    jx, jy = 1.234567e-4 * h, 2.345678e-4 * h
    T = np.asarray(triangles)
    fx, fy = T[:, :, 0], T[:, :, 1]
    # only triangles over the grid's footprint cross its columns
    near = ((fx.min(axis=1) <= ox + nx * h) & (fx.max(axis=1) >= ox) & (fy.min(axis=1) <= oy + ny * h)
            & (fy.max(axis=1) >= oy) & (T[:, :, 2].min(axis=1) < oz + nz * h))
    del fx, fy
    tri = T[near].astype(np.float64)
    # column coordinates: u = (x - ox - jx) / h - 0.5 is integer at column centres
    u = (tri[:, :, 0] - ox - jx) / h - 0.5
    w = (tri[:, :, 1] - oy - jy) / h - 0.5
    i0 = np.maximum(np.ceil(u.min(axis=1)), 0).astype(np.int64)
    i1 = np.minimum(np.floor(u.max(axis=1)), nx - 1).astype(np.int64)
    j0 = np.maximum(np.ceil(w.min(axis=1)), 0).astype(np.int64)
    j1 = np.minimum(np.floor(w.max(axis=1)), ny - 1).astype(np.int64)
    ci, cj = i1 - i0 + 1, j1 - j0 + 1
    keep = (ci > 0) & (cj > 0) & (tri[:, :, 2].min(axis=1) < oz + nz * h)
    tri, u, w, i0, j0, ci, cj = tri[keep], u[keep], w[keep], i0[keep], j0[keep], ci[keep], cj[keep]
    toggles = np.zeros(nx * ny * nz + 1, dtype=np.int64)
    count = ci * cj
    # candidates in chunks, so a fine lattice's millions of triangles stay within memory
    start = 0
    chunk = 2_000_000
    bounds = np.searchsorted(np.cumsum(count), np.arange(chunk, int(count.sum()) + chunk, chunk))
    for stop in np.unique(np.append(bounds + 1, len(count))):
        stop = int(min(stop, len(count)))
        if stop <= start:
            continue
        sl = slice(start, stop)
        start = stop
        c = count[sl]
        idx = np.repeat(np.arange(sl.start, sl.stop), c)
        local = np.arange(len(idx)) - np.repeat(np.cumsum(c) - c, c)
        ii = i0[idx] + local // cj[idx]
        jj = j0[idx] + local % cj[idx]
        pu, pw = ii.astype(float), jj.astype(float)
        uu, ww = u[idx], w[idx]
        # barycentric coordinates of the column in the projected triangle
        d = (uu[:, 1] - uu[:, 0]) * (ww[:, 2] - ww[:, 0]) - (uu[:, 2] - uu[:, 0]) * (ww[:, 1] - ww[:, 0])
        ok = d != 0
        d = np.where(ok, d, 1.0)
        l1 = ((pu - uu[:, 0]) * (ww[:, 2] - ww[:, 0]) - (uu[:, 2] - uu[:, 0]) * (pw - ww[:, 0])) / d
        l2 = ((uu[:, 1] - uu[:, 0]) * (pw - ww[:, 0]) - (pu - uu[:, 0]) * (ww[:, 1] - ww[:, 0])) / d
        l0 = 1.0 - l1 - l2
        hit = ok & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
        z = tri[idx, 0, 2] * l0 + tri[idx, 1, 2] * l1 + tri[idx, 2, 2] * l2
        kk = np.ceil((z - oz) / h - 0.5).astype(np.int64)
        kk = np.maximum(kk, 0)
        hit &= kk < nz
        flat = (ii[hit] * ny + jj[hit]) * nz + kk[hit]
        toggles += np.bincount(flat, minlength=len(toggles))
    inside = np.cumsum(toggles[:-1].reshape(nx, ny, nz) & 1, axis=2, dtype=np.int32) & 1
    return inside.astype(bool)


# --------------------------------------------------------------------------- voxel size and regions


@dataclass(frozen=True)
class LatticeGeometry:
    """What the property analysis needs of a lattice, for any kind: the cell size (spacing t for
    ``cartesian``, period a for a TPMS) sets the analysis region, the thinnest designed feature the
    voxel, and the channel width the margin of outside voxelised around a whole part.

    ``r``/``t`` only for ``cartesian`` (its nominal values and closed forms); ``unit_cell`` only for
    a TPMS (:func:`tpms_cell_features`: wall and channel measured on the solved unit cell). mm."""

    kind: str
    cell_mm: float
    feature_mm: float
    feature_label: str
    channel_mm: float
    form: Optional[str] = None
    r: Optional[float] = None
    t: Optional[float] = None
    unit_cell: Optional[dict] = None

    @property
    def cartesian(self) -> bool:
        return self.kind == "cartesian"


def cartesian_geometry(r: float, t: float) -> LatticeGeometry:
    """The paper's lattice of round channels, radius r and spacing t (mm): feature ``min(2r, t - 2r)``."""
    feature = min(2 * r, t - 2 * r)
    if not feature > 0:
        raise InputError(f"properties: lattice r = {r} mm, t = {t} mm leaves no strut (t - 2r <= 0)")
    return LatticeGeometry(kind="cartesian", cell_mm=t, feature_mm=feature, feature_label="min(2r, t-2r)",
                           channel_mm=2 * r, r=r, t=t)


def _as_geometry(lattice, t: Optional[float]) -> LatticeGeometry:
    """``lattice`` a :class:`LatticeGeometry`, or the Cartesian radius r with ``t`` the spacing."""
    if isinstance(lattice, LatticeGeometry):
        return lattice
    if t is None:
        raise InputError("properties: give a LatticeGeometry, or the Cartesian radius r and spacing t (mm)")
    return cartesian_geometry(float(lattice), float(t))


def tpms_cell_features(cell, voxels_per_period: Optional[int] = None) -> dict:
    """Wall (solid) and channel (pore) thickness of a solved TPMS unit cell (``tpms.TpmsCell``),
    measured on its mesh: the closed pore phase is voxelised (ray parity, :func:`voxelize`) on n^3
    voxels of the cell [-a/2, a/2]^3, wrapped to 3x3x3 cells (the lattice is periodic, so a sphere
    crossing the cell's walls sees its neighbours), and porespy's local thickness (largest inscribed
    sphere holding each voxel) is taken in the middle cell. n starts at TPMS_PROPERTY_CELL_VOXELS and
    is refined until the thinner phase's median has PROPERTY_VOXELS_PER_FEATURE voxels (at most
    TPMS_PROPERTY_CELL_VOXELS_MAX). Also the cell's exact surface area (TPMS faces, not the wall
    caps) and the specific surface of the infinite lattice. Lengths mm."""
    a = float(cell.period)
    n = int(voxels_per_period or tol.TPMS_PROPERTY_CELL_VOXELS)
    tri = np.asarray(cell.verts, dtype=np.float64)[np.asarray(cell.faces)]
    while True:
        h = a / n
        pore = voxelize(tri, Grid(origin=np.full(3, -0.5 * a), h=h, shape=(n, n, n)))
        mid = (slice(n, 2 * n),) * 3
        phases = {"wall": ~pore, "channel": pore}
        lt = {k: local_thickness_mm(np.tile(v, (3, 3, 3)), h)[mid] for k, v in phases.items()}
        dist = {k: distribution(lt[k][phases[k]]) for k in phases}
        thin = min(dist["wall"]["median_mm"], dist["channel"]["median_mm"])
        if thin / h >= tol.PROPERTY_VOXELS_PER_FEATURE or voxels_per_period or n >= tol.TPMS_PROPERTY_CELL_VOXELS_MAX:
            break
        n = min(int(math.ceil(tol.PROPERTY_VOXELS_PER_FEATURE * a / thin)), tol.TPMS_PROPERTY_CELL_VOXELS_MAX)
    core = tri[np.asarray(cell.wall_of_face) < 0]
    area = 0.5 * float(np.linalg.norm(np.cross(core[:, 1] - core[:, 0], core[:, 2] - core[:, 0]), axis=1).sum())
    solid = a ** 3 - float(cell.volume)
    return {"kind": cell.kind, "form": cell.form, "period_mm": a, "isovalue": float(cell.isovalue),
            "porosity": float(cell.porosity), "voxel_porosity": float(pore.mean()), "voxels_per_period": n,
            "wall": {k: dist["wall"][k] for k in ("p5_mm", "median_mm", "max_mm", "mean_mm")},
            "channel": {k: dist["channel"][k] for k in ("p5_mm", "median_mm", "max_mm", "mean_mm")},
            "surface_mm2": area, "surface_per_solid_mm-1": area / solid, "surface_per_total_mm-1": area / a ** 3,
            "method": (f"local thickness (porespy, largest inscribed sphere) of the solved unit cell's mesh voxelised "
                       f"at {n} voxels per period, periodic (3x3x3 wrap); median by volume of each phase; surface: "
                       f"the cell mesh's TPMS faces")}


def tpms_geometry(cells: Sequence) -> LatticeGeometry:
    """A TPMS lattice from its solved unit cell(s) (``tpms.TpmsCell``; a graded lattice: the cells at
    both ends of its porosity range): feature the thinnest median wall or channel over them."""
    feats = [tpms_cell_features(c) for c in cells]
    wall = min(f["wall"]["median_mm"] for f in feats)
    channel = min(f["channel"]["median_mm"] for f in feats)
    c0 = cells[0]
    unit = feats[0] if len(feats) == 1 else {"graded": True, "cells": feats}
    return LatticeGeometry(kind=c0.kind, form=c0.form, cell_mm=float(c0.period), feature_mm=min(wall, channel),
                           feature_label="the thinner of wall and channel (median local thickness of the unit cell)",
                           channel_mm=channel, unit_cell=unit)


def lattice_geometry(settings) -> LatticeGeometry:
    """The :class:`LatticeGeometry` of ``config.LatticeSettings``: Cartesian from radius and spacing, a
    TPMS from its solved unit cell (graded: the cells at porosity_near and porosity_far)."""
    if settings.kind == "cartesian":
        return cartesian_geometry(float(settings.radius_mm), float(settings.spacing_mm))
    from mandible_scaffold.scaffold import cell_cache

    tp = settings.tpms
    if tp.grading is None:
        return tpms_geometry([cell_cache.cell_for_settings(settings)[0]])
    ends = [settings.model_copy(update={"tpms": tp.model_copy(update={"grading": None, "porosity": p,
                                                                      "isovalue": None})})
            for p in (tp.grading.porosity_near, tp.grading.porosity_far)]
    return tpms_geometry([cell_cache.cell_for_settings(e)[0] for e in ends])


def voxel_size_mm(lattice, t: Optional[float], max_voxels: int, volume_mm3: float) -> tuple[float, str]:
    """Voxel edge (mm) for a box of ``volume_mm3``: the lattice's thinnest designed feature (``lattice``
    a :class:`LatticeGeometry`, or the Cartesian r with spacing ``t``: ``min(2r, t - 2r)``) over
    ``PROPERTY_VOXELS_PER_FEATURE``, coarsened if the box would exceed ``max_voxels``; with the reason."""
    geo = _as_geometry(lattice, t)
    feature, label = geo.feature_mm, geo.feature_label
    per = tol.PROPERTY_VOXELS_PER_FEATURE
    h = feature / per
    h_budget = (volume_mm3 / max_voxels) ** (1 / 3)
    if h_budget > h:
        return h_budget, (f"{feature / h_budget:.1f} voxels across the thinnest feature {label} = "
                          f"{feature:g} mm (coarsened from {per} to hold {max_voxels:.2g} voxels per region)")
    return h, f"{per} voxels across the thinnest feature {label} = {feature:g} mm"


def analysis_regions(prosthesis: np.ndarray, lattice, t: Optional[float] = None, max_voxels: int = None,
                     cells: float = None) -> list[dict]:
    """The boxes to voxelise, for prosthesis triangles ``(m, 3, 3)`` and ``lattice`` (a
    :class:`LatticeGeometry`, or the Cartesian r with spacing ``t``): the whole part when it fits in
    a cube of ``cells`` lattice cells, else such a cube at the surface point nearest to the centre of
    mass, moved inward so that it holds one cell of outside, the boundary cells and interior cells,
    with the voxel size of :func:`voxel_size_mm`.
    Returns ``[{name, grid, reason, centre_mm}]``."""
    geo = _as_geometry(lattice, t)
    cell, channel = geo.cell_mm, geo.channel_mm
    max_voxels = tol.PROPERTY_REGION_MAX_VOXELS if max_voxels is None else max_voxels
    if cells is None:
        cells = tol.PROPERTY_REGION_CELLS
        if not geo.cartesian:
            # thin TPMS sheets: fewer periods at the full voxel count, rather than a coarser voxel
            # (a hair under, so that the cube root of the budget does not read as coarsening)
            fit = max_voxels ** (1 / 3) * geo.feature_mm / tol.PROPERTY_VOXELS_PER_FEATURE / cell
            cells = min(cells, max(tol.TPMS_PROPERTY_REGION_MIN_CELLS, fit) * (1 - 1e-9))
    tri = np.asarray(prosthesis, dtype=np.float64)
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vol6 = np.einsum("ij,ij->i", tri[:, 0], cross)
    com = (vol6[:, None] * tri.sum(axis=1)).sum(axis=0) / (4 * vol6.sum())
    centres = tri.mean(axis=1)
    nearest = centres[np.argmin(np.linalg.norm(centres - com, axis=1))]
    side = cells * cell
    ext = hi - lo
    if side >= float(np.max(ext)) or float(np.prod(ext)) <= side ** 3:
        # the part fits in one region: the whole bounding box and a channel's width of outside
        h, reason = voxel_size_mm(geo, None, max_voxels, float(np.prod(ext + 2 * channel)))
        m = int(math.ceil(channel / h)) + 1
        shape = tuple(int(k) for k in np.ceil(ext / h) + 2 * m)
        return [{"name": "whole part", "grid": Grid(origin=lo - m * h, h=h, shape=shape), "reason": reason,
                 "centre_mm": [float(x) for x in 0.5 * (lo + hi)], "channel_mm": channel}]
    h, reason = voxel_size_mm(geo, None, max_voxels, side ** 3)
    n = int(math.ceil(side / h))
    # one cube from the surface inward: a cell of outside, the boundary cells, then interior cells
    # toward the centre of mass (the interior is the periodic lattice; the boundary is what varies)
    inward = com - nearest
    dist = float(np.linalg.norm(inward))
    c = nearest + (inward / dist * min(0.5 * side - cell, dist) if dist > 0 else 0.0)
    out = []
    for name, c in (("surface to interior", c),):
        origin = np.clip(c - 0.5 * n * h, lo - cell, np.maximum(hi - n * h + cell, lo - cell))
        out.append({"name": name, "grid": Grid(origin=origin, h=h, shape=(n, n, n)), "reason": reason,
                    "centre_mm": [float(x) for x in origin + 0.5 * n * h], "channel_mm": channel})
    return out


# --------------------------------------------------------------------------- voxel measures


def local_thickness_mm(phase: np.ndarray, h: float) -> np.ndarray:
    """Local thickness (diameter of the largest inscribed sphere holding each voxel, porespy's
    ``local_thickness``, method 'dt'), mm, 0 outside ``phase``."""
    import porespy as ps

    if not phase.any():
        return np.zeros(phase.shape, dtype=np.float32)
    lt = ps.filters.local_thickness(np.ascontiguousarray(phase), method="dt")
    return (2.0 * h * np.asarray(lt, dtype=np.float32)) * phase


def distribution(values_mm: np.ndarray, edges_mm: Optional[Sequence[float]] = None) -> dict:
    """Volume-weighted percentiles (p1, p5, p50, p95, max) and a histogram of per-voxel values, mm."""
    v = np.asarray(values_mm, dtype=np.float64).ravel()
    if v.size == 0:
        return {"n_voxels": 0}
    p = np.percentile(v, [1, 5, 50, 95])
    if edges_mm is None:
        edges_mm = np.linspace(0.0, float(v.max()) * 1.0001, 13)
    hist, edges = np.histogram(v, bins=np.asarray(edges_mm, dtype=float))
    return {"n_voxels": int(v.size), "p1_mm": float(p[0]), "p5_mm": float(p[1]), "median_mm": float(p[2]),
            "p95_mm": float(p[3]), "max_mm": float(v.max()), "mean_mm": float(v.mean()),
            "histogram": {"edges_mm": [float(e) for e in edges], "volume_fraction": (hist / v.size).tolist()}}


def intrusion(pore: np.ndarray, outside: np.ndarray, h: float, diameters_mm: Sequence[float]) -> dict:
    """Share of the pore volume a sphere of each diameter reaches from ``outside`` (porosimetry by
    morphological opening: sphere centres where the pore-and-outside distance is >= d/2, kept if
    connected to ``outside``, grown back by d/2). Bool arrays of one shape; h mm."""
    import edt as edt_lib
    from scipy import ndimage

    free = pore | outside
    dist = edt_lib.edt(free, black_border=False, parallel=2) * h
    total = max(int(pore.sum()), 1)
    out = []
    for d in diameters_mm:
        centres = dist >= 0.5 * d
        lab, _ = ndimage.label(centres)
        ids = np.unique(lab[outside & centres])
        ids = ids[ids > 0]
        reached_centres = np.isin(lab, ids)
        if not reached_centres.any():
            out.append(0.0)
            continue
        grown = edt_lib.edt(~reached_centres, black_border=False, parallel=2) * h <= 0.5 * d
        out.append(float((grown & pore).sum() / total))
    return {"diameters_mm": [float(d) for d in diameters_mm], "fraction_reached": out}


def connectivity(pore: np.ndarray, outside: np.ndarray) -> dict:
    """Pore voxels by component: connected to ``outside`` (6-connectivity, the strict one a grain
    must follow), or closed. Fractions of the pore volume."""
    from scipy import ndimage

    lab, n = ndimage.label(pore | outside)
    open_ids = np.unique(lab[outside])
    open_ids = open_ids[open_ids > 0]
    total = max(int(pore.sum()), 1)
    open_vox = int((np.isin(lab, open_ids) & pore).sum())
    closed_lab = np.where(pore & ~np.isin(lab, open_ids), lab, 0)
    n_closed = int(len(np.unique(closed_lab)) - 1)
    return {"connected_fraction": open_vox / total, "closed_fraction": 1 - open_vox / total,
            "closed_components": n_closed}


def voxel_specific_surface(solid: np.ndarray, h: float) -> Optional[float]:
    """Interface area per solid volume (mm^-1) inside the array: marching cubes of the lightly smoothed
    phase (binary marching cubes over-counts stair steps), open at the array faces, over the solid
    volume of the box between the outermost voxel centres."""
    from scipy import ndimage
    from skimage import measure

    if solid.all() or not solid.any():
        return None
    field = ndimage.gaussian_filter(solid.astype(np.float32), sigma=0.7, mode="nearest")
    vs, fs, _, _ = measure.marching_cubes(field, 0.5, spacing=(h, h, h))
    # the surface spans the box between the outermost voxel centres
    vol = float(solid.mean()) * float(np.prod([(n - 1) * h for n in solid.shape]))
    return float(measure.mesh_surface_area(vs, fs) / vol)


def region_properties(scaffold, prosthesis, region: dict, beam_mm: float, powder_mm: float) -> dict:
    """Voxel measures of one region: solid and pore local thickness, thin-strut share and place,
    connectivity, intrusion, voxel porosity and specific surface (marching cubes)."""
    import edt as edt_lib
    from scipy import ndimage

    g: Grid = region["grid"]
    solid = voxelize(scaffold, g)
    envelope = voxelize(prosthesis, g)
    solid &= envelope
    pore = envelope & ~solid
    h = g.h
    # the region's faces cut channels that go on: count them as open, like the outside
    border = np.zeros(g.shape, dtype=bool)
    border[[0, -1], :, :] = border[:, [0, -1], :] = border[:, :, [0, -1]] = True
    outside = ~envelope | (border & pore)
    lt_s = local_thickness_mm(solid, h)
    # the pore phase ends at the skin: spheres may not leave the part (letting them into the outside
    # inflates the median by the outside's own size), so a channel's mouth rim reads thin (known
    # bias of the low percentiles, tests/test_properties.py)
    lt_p = local_thickness_mm(pore, h)
    # distance from the part's surface, for "is the thinnest strut in a boundary cell"
    depth = edt_lib.edt(envelope, black_border=False, parallel=2) * h
    out = {"name": region["name"], "voxel_mm": h, "reason": region["reason"], "shape": list(g.shape),
           "origin_mm": [float(c) for c in g.origin], "centre_mm": region["centre_mm"],
           "envelope_fraction": float(envelope.mean())}
    if not solid.any() or not pore.any():
        out["empty"] = True
        return out
    out["solid"] = distribution(lt_s[solid])
    out["pore"] = distribution(lt_p[pore])
    thin = solid & (lt_s < beam_mm)
    out["thin_solid_fraction"] = float(thin.sum() / solid.sum())
    if thin.any():
        lab, n = ndimage.label(thin)
        sizes = np.bincount(lab.ravel())[1:]
        big = int(np.argmax(sizes)) + 1
        member = lab == big
        ijk = np.argwhere(member).mean(axis=0)
        out["thinnest_cluster"] = {"centre_mm": [float(c) for c in g.centre(ijk)],
                                   "volume_mm3": float(sizes[big - 1] * h ** 3),
                                   "depth_below_surface_mm": float(depth[member].mean())}
    p1 = out["solid"]["p1_mm"]
    sel = solid & (lt_s <= p1)
    out["thinnest_strut_depth_mm"] = float(np.median(depth[sel]))
    out["connectivity"] = connectivity(pore, outside)
    dmax = max(out["pore"]["p95_mm"], 2 * h)
    ds = sorted({*np.round(np.linspace(2 * h, dmax, 3), 6).tolist(), float(powder_mm)})
    out["intrusion"] = intrusion(pore, outside, h, ds)
    # two bisections of the step where the reach falls below half, for the throat diameter
    for _ in range(2):
        d, f = out["intrusion"]["diameters_mm"], out["intrusion"]["fraction_reached"]
        ok = [i for i, fi in enumerate(f) if fi >= 0.5]
        if not ok or ok[-1] + 1 >= len(d):
            break
        mid = round(0.5 * (d[ok[-1]] + d[ok[-1] + 1]), 6)
        got = intrusion(pore, outside, h, [mid])["fraction_reached"][0]
        pairs = sorted(zip(d + [mid], f + [got]))
        out["intrusion"] = {"diameters_mm": [a for a, _ in pairs], "fraction_reached": [b for _, b in pairs]}
    reached = dict(zip(out["intrusion"]["diameters_mm"], out["intrusion"]["fraction_reached"]))
    out["powder_trapped_fraction"] = 1.0 - reached[float(powder_mm)]
    inner = envelope.sum()
    out["porosity"] = float(pore.sum() / inner)
    out["surface_per_solid_mm-1"] = voxel_specific_surface(solid, h)
    return out


# --------------------------------------------------------------------------- models


def gibson_ashby_modulus(relative_density: float, solid_modulus_gpa: float, c: float = 1.0,
                         exponent: float = 2.0) -> float:
    """Open-cell Gibson-Ashby scaling ``E = C E_s (rho/rho_s)^n``, GPa (C = 1, n = 2: Gibson & Ashby,
    Cellular Solids, 2nd ed. 1997, eq. 5.6)."""
    return c * solid_modulus_gpa * relative_density ** exponent


def kozeny_carman_m2(porosity: float, surface_per_solid_mm: float, kozeny: float = 5.0) -> float:
    """Kozeny-Carman permeability ``k = phi^3 / (K (1 - phi)^2 S_s^2)``, m^2, S_s pore-solid area per solid
    volume (mm^-1). K = 5 (Carman) for random media; K = 2 is exact for straight round tubes along
    the flow (Hagen-Poiseuille ``phi r^2 / 8``)."""
    k_mm2 = porosity ** 3 / (kozeny * (1 - porosity) ** 2 * surface_per_solid_mm ** 2)
    return k_mm2 * 1e-6


def channel_permeability_m2(r: float, t: float) -> float:
    """Hagen-Poiseuille through the one channel family along the flow, ``pi r^4 / (8 t^2)``, m^2 (the
    crossing channels add dead ends, not flow): the lattice's own estimate."""
    return math.pi * r ** 4 / (8 * t * t) * 1e-6


# --------------------------------------------------------------------------- the metrics.json section


def _band(lo, hi, unit, source, value) -> dict:
    return {"low": lo, "high": hi, "unit": unit, "source": source,
            "in_band": None if value is None else bool(lo <= value <= hi)}


def _warn(code: str, message: str) -> dict:
    return {"code": code, "message": message, "serious": False}


def _pooled_measures(measured: list) -> dict:
    """The regions' voxel measures pooled: medians of the medians, the smallest 5th percentiles,
    the worst connectivity, trapped powder and thin solid, the narrowest median intrusion."""
    def pooled(key, stat):
        vals = [g[key][stat] for g in measured if key in g and stat in g[key]]
        if not vals:
            return None
        return min(vals) if stat in ("p1_mm", "p5_mm") else float(np.median(vals))

    pore_med, strut_med = pooled("pore", "median_mm"), pooled("solid", "median_mm")
    pore_p5, strut_p5 = pooled("pore", "p5_mm"), pooled("solid", "p5_mm")
    conn = min((g["connectivity"]["connected_fraction"] for g in measured), default=None)
    trapped = max((g["powder_trapped_fraction"] for g in measured), default=None)
    thin = max((g["thin_solid_fraction"] for g in measured), default=None)
    thin_where = next((g.get("thinnest_cluster") for g in sorted(measured, key=lambda g: -g["thin_solid_fraction"])
                       if g.get("thinnest_cluster")), None)
    # median intrusion diameter: the largest sphere reaching half the pore volume
    throats = []
    for g in measured:
        d, f = g["intrusion"]["diameters_mm"], g["intrusion"]["fraction_reached"]
        ok = [di for di, fi in zip(d, f) if fi >= 0.5]
        throats.append(max(ok) if ok else 0.0)
    throat = min(throats) if throats else None
    return {"pore_med": pore_med, "strut_med": strut_med, "pore_p5": pore_p5, "strut_p5": strut_p5, "conn": conn,
            "trapped": trapped, "thin": thin, "thin_where": thin_where, "throat": throat}


def _nominals(geo: LatticeGeometry) -> tuple[dict, dict]:
    """The designed pore and strut sizes: Cartesian 2r and t - 2r; a TPMS its unit cell's median
    channel and wall local thickness, with the method (a graded TPMS: the range over its end cells)."""
    if geo.cartesian:
        return {"nominal": 2 * geo.r}, {"nominal": geo.t - 2 * geo.r}
    cells = geo.unit_cell["cells"] if geo.unit_cell.get("graded") else [geo.unit_cell]
    how = ("median local thickness of the solved unit cell (no Cartesian nominal), " + cells[0]["method"]
           + ("; graded: [porosity_near cell, porosity_far cell]" if len(cells) > 1 else ""))
    pick = (lambda k: cells[0][k]["median_mm"]) if len(cells) == 1 else (lambda k: [c[k]["median_mm"] for c in cells])
    return {"nominal": pick("channel"), "nominal_method": how}, {"nominal": pick("wall"), "nominal_method": how}


def _geometry_entries(m: dict, geo: LatticeGeometry, beam_diameter_mm: float, vox: str) -> dict:
    """Pore and strut sizes and the smallest of each (``m``: :func:`_pooled_measures`)."""
    pore_med, strut_med, pore_p5, strut_p5 = m["pore_med"], m["strut_med"], m["pore_p5"], m["strut_p5"]
    thin, thin_where = m["thin"], m["thin_where"]
    P = tol.PORE_RECOMMENDED_MM
    pore_nominal, strut_nominal = _nominals(geo)
    cell_words = "one spacing t" if geo.cartesian else "one period a"
    return {
        "pore_size": {"value": pore_med, "unit": "mm", "p5": pore_p5,
                      "method": "median local thickness of the pore space (diameter of the largest sphere "
                                "inside the channels holding each pore voxel; porespy local_thickness on a "
                                "voxelisation, " + vox + ")",
                      "band": _band(P[0], P[1], "mm", "recommended 300-600 µm for bone ingrowth (at least "
                                                        f"{tol.PORE_MIN_MM * 1000:.0f} µm)", pore_med),
                      **pore_nominal},
        "smallest_opening": {"value": pore_p5, "unit": "mm",
                             "printable": None if pore_p5 is None else bool(pore_p5 >= beam_diameter_mm),
                             "method": "5th percentile of the pore local thickness (by volume) over the regions",
                             "band": _band(tol.PORE_MIN_MM, math.inf, "mm", "at least 100 µm", pore_p5)},
        "strut_thickness": {"value": strut_med, "unit": "mm", "p5": strut_p5,
                            "method": "median local thickness of the solid (porespy local_thickness, " + vox + ")",
                            "band": _band(beam_diameter_mm, math.inf, "mm",
                                          "at least fabrication.beam_diameter_mm (SLS laser spot)", strut_med),
                            **strut_nominal},
        "smallest_strut": {"value": strut_p5, "unit": "mm",
                           "method": "5th percentile of the solid local thickness (by volume) over the regions; "
                                     "where: the largest connected cluster of solid thinner than the beam (centre "
                                     "LPS mm, mean depth below the part's surface; in boundary cells when less "
                                     f"than {cell_words} deep)",
                           "band": _band(beam_diameter_mm, math.inf, "mm", "fabrication.beam_diameter_mm", strut_p5),
                           "thin_solid_fraction": thin, "where": thin_where,
                           "in_boundary_cells": None if thin_where is None else
                           bool(thin_where["depth_below_surface_mm"] < geo.cell_mm),
                           "printable": None if strut_p5 is None else bool(strut_p5 >= beam_diameter_mm)},
    }


def _band_warnings(props: dict, review: str = "the lattice radius and spacing") -> list:
    """One warning per property outside its band."""
    warnings = []
    labels = {"pore_size": ("pore_size_out_of_band", "median pore size", "{:.3g} mm"),
              "smallest_opening": ("small_openings", "smallest opening (5th percentile of the pore local thickness)",
                                   "{:.3g} mm"),
              "strut_thickness": ("struts_below_beam", "median strut thickness", "{:.3g} mm"),
              "smallest_strut": ("thin_struts", "smallest strut (5th percentile of the solid local thickness)",
                                 "{:.3g} mm"),
              "porosity": ("porosity_out_of_band", "porosity", "{:.1%}"),
              "interconnectivity": ("closed_pores", "share of the pore space open to the outside", "{:.1%}"),
              "throat_diameter": ("narrow_throats", "median intrusion (throat) diameter", "{:.3g} mm"),
              "trapped_powder": ("trapped_powder", f"share of the pore volume a {tol.POWDER_ESCAPE_MM} mm sphere "
                                                   f"cannot reach (powder may stay inside)", "{:.1%}"),
              "stiffness": ("stiffness_out_of_band", "estimated stiffness (Gibson-Ashby)", "{:.3g} GPa"),
              "permeability": ("permeability_out_of_band", "estimated permeability (Kozeny-Carman)", "{:.3g} m^2")}
    for key, (code, what, fmt) in labels.items():
        p = props[key]
        b = p.get("band")
        if b and b["in_band"] is False:
            unit = "" if b["unit"] == "fraction" else f" {b['unit']}"
            if b["unit"] == "fraction":
                rng = f"{b['low']:.0%}-{b['high']:.0%}"
            elif math.isinf(b["high"]):
                rng = f"at least {b['low']:.3g}{unit}"
            else:
                rng = f"{b['low']:.3g}-{b['high']:.3g}{unit}"
            warnings.append(_warn(code, f"{what} {fmt.format(p['value'])} is outside {rng} ({b['source']}); "
                                        f"review {review}"))
    return warnings


def _stiffness_entry(geo: LatticeGeometry, rho: float, es: float) -> dict:
    """Gibson-Ashby ``E = C E_s rho^n``: the paper's channels with the open-cell C = 1, n = 2; a TPMS with
    the same n = 2 stated as the bending-dominated bound, not a fit for the kind (see docs/tpms.md)."""
    e_ga = gibson_ashby_modulus(rho, es)
    band = _band(*tol.TRABECULAR_MODULUS_GPA, "GPa", "trabecular bone", e_ga)
    solid = f"E_s = {es:g} GPa (tolerances.SOLID_MODULUS_GPA, PCL 0.3-0.4 GPa bulk)"
    if geo.cartesian:
        return {"value": e_ga, "unit": "GPa",
                "method": "Gibson-Ashby open-cell scaling E = C E_s (1 - porosity)^n, C = 1, n = 2, " + solid,
                "relative_density": rho, "band": band}
    return {"value": e_ga, "unit": "GPa", "relative_density": rho, "band": band,
            "upper_bound_gpa": rho * es,
            "method": (f"{geo.form} {geo.kind}: Gibson-Ashby open-cell scaling E = C E_s (1 - porosity)^n with "
                       f"C = 1, n = 2 (Gibson & Ashby 1997, eq. 5.6), {solid}. This is the bending-dominated bound, "
                       f"NOT a fit for this kind and form: no fitted C and n for it were verified. Maskery et al. "
                       f"2018 (Polymer 152:62-71) found skeletal gyroid and diamond bending-dominated, primitive "
                       f"stretching and buckling; Al-Ketan, Rowshan & Abu Al-Rub 2018 (Addit. Manuf. 19:167-183) "
                       f"sheet TPMS near stretching-dominated (then n = 2 underestimates), skeletal bending-"
                       f"dominated. upper_bound_gpa: the Voigt bound rho E_s (n = 1, C = 1), no lattice is stiffer")}


def _transport_entries(geo: LatticeGeometry, phi: float, ss_solid: float, per_total: float) -> dict:
    """Specific surface and Kozeny-Carman permeability; the closed forms of the infinite lattice: the
    Cartesian channels', or the TPMS unit cell's exact surface and porosity from its mesh."""
    k_kc = kozeny_carman_m2(phi, ss_solid)
    kc = ("Kozeny-Carman k = phi^3 / (5 (1 - phi)^2 S^2) with the mesh porosity and the specific surface per "
          "solid volume")
    band = _band(*tol.TRABECULAR_PERMEABILITY_M2, "m^2", "trabecular bone", k_kc)
    surface = {"value": ss_solid, "unit": "mm^-1",
               "method": "surface area per solid volume (BS/BV: channel walls and outer skin) from the scaffold "
                         "mesh, A_scaffold / V_scaffold (whole part)", "per_total_volume": per_total}
    if geo.cartesian:
        r, t = geo.r, geo.t
        surface["infinite_lattice"] = lattice_specific_surface(r, t)["per_solid_mm-1"] if 2 * r < t else None
        surface["band"] = None
        return {"specific_surface": surface,
                "permeability": {"value": k_kc, "unit": "m^2", "method": kc,
                                 "channel_estimate_m2": channel_permeability_m2(r, t) if 2 * r < t else None,
                                 "band": band}}
    cell = None if geo.unit_cell.get("graded") else geo.unit_cell
    surface["infinite_lattice"] = None if cell is None else cell["surface_per_solid_mm-1"]
    surface["infinite_lattice_method"] = ("the solved unit cell's TPMS surface area (its mesh, wall caps excluded) "
                                          "over its solid volume" if cell else "graded: no single unit cell")
    surface["band"] = None
    k_cell = None if cell is None else kozeny_carman_m2(cell["porosity"], cell["surface_per_solid_mm-1"])
    return {"specific_surface": surface,
            "permeability": {"value": k_kc, "unit": "m^2", "band": band, "unit_cell_estimate_m2": k_cell,
                             "method": kc + " (whole part). Carman's form and constant K = 5 (Carman 1937, Trans. "
                                       "Inst. Chem. Eng. 15:150) for granular media, applied unchanged to the "
                                       f"{geo.form} {geo.kind}: TPMS-fitted Kozeny constants exist (Bedding-Tyrrell et al. "
                                       "2025, J. Manuf. Mater. Process. 9:72, by CFD) but their values were not "
                                       "verified here, so this is an estimate, not a measured or simulated "
                                       "permeability. unit_cell_estimate_m2: "
                                       "the same form with the infinite lattice's porosity and specific surface "
                                       "(the unit cell's mesh)"}}


def scaffold_properties(scaffold_mesh, prosthesis_mesh, lattice, t: Optional[float] = None,
                        beam_diameter_mm: float = 0.4, solid_modulus_gpa: Optional[float] = None,
                        max_voxels: Optional[int] = None, cells: Optional[float] = None,
                        measured: Optional[Mapping[str, float]] = None) -> dict:
    """The ``properties`` section of ``metrics.json`` and its warnings.

    ``scaffold_mesh``, ``prosthesis_mesh``: triangles ``(m, 3, 3)`` mm of closed meshes
    (:func:`load_triangles`). ``lattice``: a :class:`LatticeGeometry` (:func:`lattice_geometry`, any
    kind), or the Cartesian channel radius r (mm) with ``t`` the spacing. ``measured``:
    ``{"scaffold_area_mm2", "scaffold_volume_mm3", "prosthesis_volume_mm3"}`` of these same meshes
    when their stages' QA measured them already (a fine scaffold's 7 M triangles take 1-2 s to sum
    again); else computed here.
    Each property is ``{value, unit, method, band}``; ``regions`` holds the voxel measures.
    Returns ``{"properties": {...}, "warnings": [dict, ...]}``.
    """
    geo = _as_geometry(lattice, t)
    es = tol.SOLID_MODULUS_GPA if solid_modulus_gpa is None else float(solid_modulus_gpa)
    if measured:
        a_s, v_s, v_p = (float(measured[k]) for k in ("scaffold_area_mm2", "scaffold_volume_mm3",
                                                      "prosthesis_volume_mm3"))
    else:
        a_s, v_s = mesh_area_volume(scaffold_mesh)
        _, v_p = mesh_area_volume(prosthesis_mesh)
    if not (v_s > 0 and v_p > v_s):
        raise InputError(f"properties: need 0 < V_scaffold ({v_s:.6g} mm^3) < V_prosthesis ({v_p:.6g} mm^3); "
                         f"check that scaffold.stl and prosthesis.stl are closed and belong together")
    phi = (v_p - v_s) / v_p
    regions = [region_properties(scaffold_mesh, prosthesis_mesh, reg, beam_diameter_mm, tol.POWDER_ESCAPE_MM)
               for reg in analysis_regions(prosthesis_mesh, geo, None, max_voxels, cells)]
    measured = [g for g in regions if not g.get("empty")]

    m = _pooled_measures(measured)
    conn, trapped, throat = m["conn"], m["trapped"], m["throat"]
    # all of the scaffold's surface (channel walls and the outer skin) is surface cells can settle on
    transport = _transport_entries(geo, phi, a_s / v_s, a_s / v_p)
    h = regions[0]["voxel_mm"] if regions else None
    vox = (f"voxel {h:.4g} mm, {' and '.join(g['name'] for g in regions)} cubes of {regions[0]['shape'][0]}^3 "
           f"voxels, see regions") if regions else ""
    props = {
        **_geometry_entries(m, geo, beam_diameter_mm, vox),
        "porosity": {"value": phi, "unit": "fraction", "method": "(V_prosthesis - V_scaffold) / V_prosthesis "
                                                                 "from the mesh volumes (whole part)",
                     "band": _band(*tol.POROSITY_RANGE, "fraction", "50-90 % for bone scaffolds", phi)},
        "interconnectivity": {"value": conn, "unit": "fraction",
                              "method": "share of the pore voxels 6-connected to the outside of the part or to "
                                        "a region face (the lattice goes on beyond it); smallest over the regions",
                              "band": _band(tol.INTERCONNECTIVITY_MIN, 1.0, "fraction",
                                            "all pores open (closed pores hold unsintered powder)", conn)},
        "throat_diameter": {"value": throat, "unit": "mm",
                            "method": "median intrusion diameter: the largest sphere that reaches half the pore "
                                      "volume from the outside (morphological porosimetry, as mercury "
                                      "intrusion); smallest over the regions",
                            "band": _band(tol.PORE_MIN_MM, math.inf, "mm", "at least 100 µm", throat)},
        "trapped_powder": {"value": trapped, "unit": "fraction",
                           "method": f"share of the pore volume a sphere of {tol.POWDER_ESCAPE_MM} mm "
                                     f"(tolerances.POWDER_ESCAPE_MM, loose SLS powder clump) cannot reach from "
                                     f"outside: closed and nearly closed pores; largest over the regions",
                           "band": _band(0.0, tol.TRAPPED_POWDER_MAX, "fraction",
                                         "powder must leave the pores before implantation", trapped)},
        "specific_surface": transport["specific_surface"],
        "stiffness": _stiffness_entry(geo, 1 - phi, es),
        "permeability": transport["permeability"],
    }
    if not geo.cartesian:
        props["unit_cell"] = {**geo.unit_cell, "feature_mm": geo.feature_mm, "feature": geo.feature_label}
    warnings = _band_warnings(props, "the lattice radius and spacing" if geo.cartesian else
                              "lattice.tpms (period_mm, porosity or isovalue)")
    for p in props.values():
        b = p.get("band")
        if b and math.isinf(b["high"]):
            b["high"] = None
    return {"properties": {**props, "regions": regions,
                           "voxel_size": {"value": h, "unit": "mm", "method": regions[0]["reason"] if regions else None}},
            "warnings": warnings}
