"""Cartesian lattice scaffold (paper §4.1): prosthesis minus three orthogonal families of channels.

The channels are n-gonal prisms ("cylinders" of radius r with n segments, a vertex at angle 0 like
``manifold3d.Manifold.cylinder``), spacing t centre to centre, along the three axes of a lattice frame
(world axes, the prosthesis' principal axes, or a given rotation) through the nodes
``origin + t * (i, j, k)``. Their union is the *negative*; the scaffold is prosthesis − negative.

Method (exact, no voxels; one Boolean)
--------------------------------------
Unioning thousands of long cylinders with each other is what makes the plain approach slow. The
lattice is periodic, so its negative is assembled from one **unit cell**: the exact manifold3d union
of the three prisms of length t inside the t×t×t cell centred on a node, computed once per (r, t, n).
Since r < t/2, each cell wall holds exactly one channel cross-section, the same n-gon on opposite
walls. The cell surface without those six wall discs (the *core*) is copied to every cell with numpy
and the copies are welded *topologically*: the ring vertex k of the wall between two cells gets one
global id, so the rings match exactly and no geometric tolerance is involved. Walls without a
neighbour are closed by the disc (an n-gon fan), so any set of cells gives a closed, oriented
2-manifold solid equal to the union of the channels restricted to those cells.

Only cells that meet the prosthesis are tiled. Cells whose box (grown by a margin) meets a surface
triangle are *surface cells*; every other cell is wholly inside or wholly outside, told by
manifold3d's winding number of the prosthesis at its node. Only the surface cells' negative goes
through the single manifold3d subtraction; the *interior cells* are far from the prosthesis surface,
so their part of the scaffold is just their channel walls, turned inside out: those are tiled
straight into the output and welded onto the Boolean result along the discs of the walls between
surface and interior cells (found by exact coordinates; if that seam cannot be closed exactly, the
full negative is subtracted instead). Across walls shared by two tiled cells the channel sides are
re-triangulated once per (r, t, n) (:func:`wall_merge`): the two coplanar half-strips of each prism
side become one strip without the wall's ring vertices, about halving those triangles (the scaffold
then has ~1.2x the triangles of the plain Boolean instead of ~1.9x). Nothing is approximated: the result is the same solid as
prosthesis − (union of all channels), the same as a plain manifold3d batch Boolean (tested).

The result is checked (manifold3d status, trimesh ``is_volume`` or the equivalent vectorised
edge-pairing test for big meshes), split into shells: floating solid fragments are counted, measured
and removed; enclosed cavities (pores not connected to the outside) are counted and reported.
"""

from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass
from typing import Any, Optional, Union

import manifold3d as m3d
import numpy as np

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import ConfigError, InputError, QAError
from mandible_scaffold.meshqa import (manifold_refusals, separate_float32_coincident, shells, signed_volume,
                                     vertex_components)
from mandible_scaffold.config import LatticeSettings, parse_lattice

SettingsLike = Union[LatticeSettings, dict]

# --------------------------------------------------------------------------- small mesh helpers


def _to_manifold(vertices: np.ndarray, faces: np.ndarray, error=QAError, ctx=None) -> m3d.Manifold:
    """A Manifold from a float64 mesh; a mesh manifold3d refuses raises ``error`` (manifold3d 4
    raises ManifoldError from the constructor where 3.x returned a Manifold whose status() says why).
    ``ctx``: an ``m3d.ExecutionContext`` to ingest under (``ctx.from_mesh``: the same Manifold, but
    the conversion releases the GIL and can be cancelled, for a worker thread)."""
    mesh = m3d.Mesh64(vert_properties=np.ascontiguousarray(vertices, dtype=np.float64),
                      tri_verts=np.ascontiguousarray(faces, dtype=np.uint64))
    try:
        return m3d.Manifold(mesh) if ctx is None else ctx.from_mesh(mesh)
    except manifold_refusals() as exc:
        if isinstance(exc, getattr(m3d, "ManifoldCancelled", ())):
            raise
        raise error(f"manifold3d refuses the mesh ({len(faces)} triangles): {exc}") from None


def checked_solid(vertices: np.ndarray, faces: np.ndarray, name: str, *, error=InputError, use_trimesh: bool = True):
    """``(Manifold, check_solid info)`` of an input solid; a mesh manifold3d refuses raises ``error``
    naming what is wrong with it (open edges, winding: :func:`check_solid`'s words) before
    manifold3d's own terse reason (4.0 refuses in the constructor)."""
    try:
        man = _to_manifold(vertices, faces, error=error)
    except error as refused:
        check_solid(vertices, faces, name, error=error, use_trimesh=True)
        raise error(f"{name}: {refused}") from None
    return man, check_solid(vertices, faces, name, error=error, manifold=man, use_trimesh=use_trimesh)


def _from_manifold(man: m3d.Manifold) -> tuple[np.ndarray, np.ndarray]:
    mesh = man.to_mesh64()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts).astype(np.int64)
    return np.array(verts, dtype=np.float64, order="C"), faces.reshape(-1, 3)


def edges_paired(faces: np.ndarray, n_vertices: int) -> bool:
    """True when every directed edge occurs exactly once and so does its reverse.

    That is trimesh's ``is_watertight`` and ``is_winding_consistent`` together (closed, oriented,
    edge-manifold), with one integer sort: each undirected edge key ``2 * (lo * N + hi) + (a > b)``
    must occur as exactly the pair (forward, backward).
    """
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    key = np.minimum(a, b) * n_vertices + np.maximum(a, b)
    key = 2 * key + (a > b)
    key.sort()
    even, odd = key[0::2], key[1::2]
    if len(even) != len(odd):
        return False
    if np.any(even & 1) or np.any(odd != even + 1):
        return False
    return bool(np.all(even[1:] > odd[:-1]))


def check_solid(vertices: np.ndarray, faces: np.ndarray, name: str, *, error=QAError,
                manifold: Optional[m3d.Manifold] = None, use_trimesh: bool = False,
                volume: Optional[float] = None) -> dict:
    """Validate a closed solid before or after a Boolean; raise ``error`` naming ``name``.

    Always: finite vertices, closed and consistently oriented (:func:`edges_paired`, the same
    predicate as trimesh's ``is_watertight`` + ``is_winding_consistent``), positive signed volume
    (together: trimesh's ``is_volume``), and the manifold3d ``status()`` of ``manifold`` when given.
    ``use_trimesh`` also runs trimesh ``is_volume`` itself (meshes up to
    ``LATTICE_FULL_CHECK_MAX_TRIANGLES``), for input meshes. ``volume``: the signed volume of these
    very faces when the caller has summed it already (the scaffold's kept shells,
    :func:`_mesh_shells`: the same divergence-theorem sum, so the same test, without a second pass).
    """
    nf = len(faces)
    info: dict[str, Any] = {"triangles": int(nf)}
    problems = []
    if nf == 0:
        raise error(f"{name}: empty mesh (no triangles)")
    if not np.isfinite(vertices).all():
        problems.append("non-finite vertex coordinates")
    checks = ["edge pairing (watertight + winding consistent)", "volume > 0"]
    if use_trimesh and nf <= tol.LATTICE_FULL_CHECK_MAX_TRIANGLES:
        import trimesh

        checks.append("trimesh is_volume")
        tm = trimesh.Trimesh(vertices, faces, process=False)
        if not tm.is_watertight:
            problems.append("not watertight (open edges, or edges shared by more than two triangles)")
        elif not tm.is_winding_consistent:
            problems.append("triangle winding is inconsistent")
        elif not tm.is_volume:
            problems.append(f"trimesh is_volume is False (signed volume {tm.volume:.6g} mm^3)")
    if not problems and not edges_paired(faces, len(vertices)):
        problems.append("not closed and consistently oriented (some directed edge is unpaired or repeated)")
    vol = (signed_volume(vertices, faces) if volume is None else float(volume)) if not problems else float("nan")
    if not problems and not vol > 0:
        problems.append(f"signed volume {vol:.6g} mm^3 is not positive (inside out?)")
    if manifold is not None:
        checks.append("manifold3d status")
        status = manifold.status()
        info["manifold_status"] = status.name
        if status != m3d.Error.NoError:
            problems.append(f"manifold3d status {status.name}")
    info["checks"] = checks
    if problems:
        raise error(f"{name} ({nf} triangles) is not a valid closed solid: " + "; ".join(problems))
    info["volume_mm3"] = vol
    return info


def check_manifold(man: m3d.Manifold, vertices: np.ndarray, name: str, *, error=QAError) -> dict:
    """Validate a solid built by this module before a Boolean, from its manifold3d form alone.

    manifold3d's constructor pairs every halfedge with its reverse, so ``status() == NoError``
    already means closed, oriented and edge-manifold (what :func:`edges_paired` tests); with finite
    vertices and a positive volume that is trimesh's ``is_volume``, without a second pass over the
    edges. Input meshes (the prosthesis) go through :func:`check_solid` instead.
    """
    status = man.status()
    problems = []
    if not np.isfinite(vertices).all():
        problems.append("non-finite vertex coordinates")
    if status != m3d.Error.NoError:
        problems.append(f"manifold3d status {status.name}")
    vol = float(man.volume()) if status == m3d.Error.NoError else float("nan")
    if not problems and not vol > 0:
        problems.append(f"volume {vol:.6g} mm^3 is not positive (inside out?)")
    if problems:
        raise error(f"{name} ({man.num_tri()} triangles) is not a valid closed solid: " + "; ".join(problems))
    return {"triangles": int(man.num_tri()), "manifold_status": status.name, "volume_mm3": vol,
            "checks": ["manifold3d status (halfedges paired: closed, oriented)", "volume > 0"]}


# --------------------------------------------------------------------------- sample solid


#: Superellipsoid exponent giving 12.8 cm^3 in a 50 x 30 x 20 mm box: volume fraction
#: Gamma(1 + 1/p)^3 / Gamma(1 + 3/p) = 12800 / 30000.
SAMPLE_EXPONENT = 1.6702080071317327


def bone_like_solid(size_mm=(50.0, 30.0, 20.0), exponent: float = SAMPLE_EXPONENT,
                    subdivisions: int = 6, center=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """The sample prosthesis of the tests and benchmarks: a smooth superellipsoid.

    ``|x/a|^p + |y/b|^p + |z/c|^p <= 1`` with semi-axes ``size/2`` (default 25, 15, 10 mm) and
    ``p = 1.670``, chosen so the exact solid holds 12.8 cm^3 (the size and volume of the bone-like
    test solid of the speed issue; a flattened, slightly pinched bar like a piece of mandible body).
    Meshed by projecting an icosphere radially onto the surface (star-shaped, so watertight and
    manifold); ``subdivisions=6`` gives 81 920 triangles and 12.797 cm^3.
    """
    a, b, c = (0.5 * float(s) for s in size_mm)
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    u = ico.vertices
    p = float(exponent)
    s = (np.abs(u[:, 0] / a) ** p + np.abs(u[:, 1] / b) ** p + np.abs(u[:, 2] / c) ** p) ** (-1.0 / p)
    return trimesh.Trimesh(u * s[:, None] + np.asarray(center, float), ico.faces.copy(), process=False)


# --------------------------------------------------------------------------- prisms and the unit cell


def polygon(r: float, n: int) -> np.ndarray:
    """(n, 2) vertices of the channel cross-section: regular n-gon of circumradius r, vertex at angle 0."""
    th = 2.0 * np.pi * np.arange(n) / n
    return np.stack([r * np.cos(th), r * np.sin(th)], axis=1)


def prism_mesh(axis: int, r: float, n: int, lo: float, hi: float, center_bc=(0.0, 0.0)):
    """Closed outward-oriented n-gonal prism along ``axis`` from ``lo`` to ``hi``.

    The cross-section lies in the cyclic coordinates (b, c) = (axis+1, axis+2) mod 3, centred at
    ``center_bc``, so the three families are related by the cyclic permutation x -> y -> z.
    """
    poly = polygon(r, n)
    A, B, C = axis, (axis + 1) % 3, (axis + 2) % 3
    V = np.zeros((2 * n, 3))
    V[:n, A], V[n:, A] = lo, hi
    V[:, B] = np.tile(poly[:, 0] + center_bc[0], 2)
    V[:, C] = np.tile(poly[:, 1] + center_bc[1], 2)
    k = np.arange(n)
    k1 = (k + 1) % n
    side = np.concatenate([np.stack([k, k1, n + k1], 1), np.stack([k, n + k1, n + k], 1)])
    fan = np.stack([np.zeros(n - 2, int), np.arange(1, n - 1), np.arange(2, n)], 1)
    F = np.concatenate([side, fan[:, ::-1], n + fan])
    # (b, c) counter-clockwise and b x c = a: the top fan faces +a (outward), the sides face outward.
    return V, F.astype(np.int64)


@dataclass(frozen=True)
class UnitCell:
    """Exact union of the three channels in the cell [-t/2, t/2]^3, without its six wall discs."""

    r: float
    t: float
    n: int
    verts: np.ndarray        # (V, 3) cell-local coordinates; wall vertices snapped to the exact n-gon
    core_faces: np.ndarray   # (F, 3) outward-oriented (out of the pore solid), no wall discs
    interior: np.ndarray     # indices of vertices not on a wall
    wall_of: np.ndarray      # (V,) wall 2*axis + side (side 0: -t/2, 1: +t/2), or -1
    ring_k: np.ndarray       # (V,) index k of the wall vertex on its n-gon, or -1
    volume: float            # volume of the closed cell solid (pore volume per cell)
    core_volume_term: float  # sum of det/6 over core faces (translation invariant, see module doc)

    @property
    def fan(self) -> np.ndarray:
        """Triangulation (ring indices) of a wall disc facing +axis."""
        n = self.n
        return np.stack([np.zeros(n - 2, np.int64), np.arange(1, n - 1), np.arange(2, n)], 1)

    def wall_ring(self, wall: int) -> np.ndarray:
        """Vertex indices of a wall's ring, ordered by k."""
        idx = np.nonzero(self.wall_of == wall)[0]
        out = np.empty(self.n, np.int64)
        out[self.ring_k[idx]] = idx
        return out


@functools.lru_cache(maxsize=32)
def unit_cell(r: float, t: float, n: int) -> UnitCell:
    """The unit cell for (r, t, n): one manifold3d union of three prisms of length t, cached."""
    if not 0 < r < t / 2:
        raise ConfigError(f"lattice: radius {r} mm must be in (0, spacing/2 = {t / 2}) mm")
    prisms = [_to_manifold(*prism_mesh(a, r, n, -t / 2, t / 2)) for a in range(3)]
    for a, p in enumerate(prisms):
        if p.status() != m3d.Error.NoError or not p.volume() > 0:
            raise QAError(f"lattice unit cell: prism along axis {a} is invalid ({p.status().name})")
    cell = m3d.Manifold.batch_boolean(prisms, m3d.OpType.Add)
    if cell.status() != m3d.Error.NoError:
        raise QAError(f"lattice unit cell (r={r}, t={t}, n={n}): union failed ({cell.status().name})")
    V, F = _from_manifold(cell)
    poly = polygon(r, n)
    wall_of = np.full(len(V), -1, np.int64)
    ring_k = np.full(len(V), -1, np.int64)
    eps = 1e-9 * t
    for a in range(3):
        B, C = (a + 1) % 3, (a + 2) % 3
        for side, sgn in enumerate((-1.0, 1.0)):
            on = np.nonzero(np.abs(V[:, a] - sgn * t / 2) < eps)[0]
            ang = np.arctan2(V[on, C], V[on, B])
            k = np.rint(ang / (2 * np.pi / n)).astype(np.int64) % n
            if len(on) != n or len(np.unique(k)) != n or not np.allclose(V[on][:, [B, C]], poly[k], atol=eps):
                raise QAError(f"lattice unit cell (r={r}, t={t}, n={n}): wall {'-+'[side]}{'xyz'[a]} does not "
                              f"hold exactly the channel's n-gon ({len(on)} vertices)")
            wall_of[on] = 2 * a + side
            ring_k[on] = k
            V[on, a] = sgn * t / 2
            V[on, B], V[on, C] = poly[k, 0], poly[k, 1]
    w = wall_of[F]
    disc = (w[:, 0] >= 0) & (w[:, 0] == w[:, 1]) & (w[:, 1] == w[:, 2])
    if disc.sum() != 6 * (n - 2):
        raise QAError(f"lattice unit cell: expected {6 * (n - 2)} wall-disc triangles, found {int(disc.sum())}")
    core = F[~disc]
    a_, b_, c_ = V[core[:, 0]], V[core[:, 1]], V[core[:, 2]]
    term = float(np.einsum("ij,ij->", a_, np.cross(b_, c_))) / 6.0
    return UnitCell(r=float(r), t=float(t), n=int(n), verts=V, core_faces=core,
                    interior=np.nonzero(wall_of < 0)[0], wall_of=wall_of, ring_k=ring_k,
                    volume=float(cell.volume()), core_volume_term=term)


@dataclass(frozen=True)
class WallMerge:
    """How to re-triangulate the channel sides across a wall shared by two tiled cells.

    Each prism side face k of the axis-a channel is split by the wall between the lower cell A
    (its + wall) and the upper cell B (its - wall) into two coplanar half-strips, each touching the
    wall only at the ring vertices k and k+1, which lie on the straight prism edges. Per axis:
    ``drop_plus`` / ``drop_minus`` are the core faces of those half-strips in A / in B, and
    ``faces`` (M, 3, 2) the triangulation of the merged strips without the ring vertices, corner =
    (0: vertex of A, 1: vertex of B; cell-local vertex index). Same planar regions and orientation,
    fewer triangles; the ring vertices become unused.
    """

    drop_plus: tuple
    drop_minus: tuple
    faces: tuple


@functools.lru_cache(maxsize=32)
def wall_merge(r: float, t: float, n: int) -> Optional[WallMerge]:
    """The :class:`WallMerge` of the unit cell (r, t, n), or None when its half-strips are not of
    the expected form (then tilings keep the walls' ring vertices)."""
    cell = unit_cell(r, t, n)
    V, F, nv = cell.verts, cell.core_faces, len(cell.verts)
    step = 2.0 * np.pi / n
    eps = 1e-9 * t
    drops_p, drops_m, merged = [], [], []
    for a in range(3):
        B, C = (a + 1) % 3, (a + 2) % 3
        ring_p, ring_m = cell.wall_ring(2 * a + 1), cell.wall_ring(2 * a)
        tp = np.nonzero((cell.wall_of[F] == 2 * a + 1).any(axis=1))[0]
        tm = np.nonzero((cell.wall_of[F] == 2 * a).any(axis=1))[0]
        if np.any((cell.wall_of[F[tp]] == 2 * a).any(axis=1)):
            return None                                   # a triangle spans the cell: no strips
        # combined vertex ids: A's local i -> i, B's local i -> nv + i, B's - ring == A's + ring
        ids_b = nv + np.arange(nv)
        ids_b[ring_m] = ring_p
        P = np.concatenate([V, V + t * np.eye(3)[a]])
        tris = np.concatenate([F[tp], ids_b[F[tm]]])
        cen = P[tris].mean(axis=1)
        k_of = np.floor(np.mod(np.arctan2(cen[:, C], cen[:, B]), 2 * np.pi) / step).astype(np.int64) % n
        out = []
        for k in range(n):
            grp = tris[k_of == k]
            if len(grp) == 0:
                return None
            e = np.concatenate([grp[:, [0, 1]], grp[:, [1, 2]], grp[:, [2, 0]]])
            es = {tuple(x) for x in e.tolist()}
            bnd = [x for x in e.tolist() if (x[1], x[0]) not in es]
            nxt = dict(bnd)
            if len(nxt) != len(bnd):
                return None
            loop = [bnd[0][0]]
            while True:
                v = nxt.get(loop[-1])
                if v is None:
                    return None
                if v == loop[0]:
                    break
                loop.append(v)
                if len(loop) > len(bnd):
                    return None
            if len(loop) != len(bnd):
                return None                               # not a single boundary loop
            corners = {int(ring_p[k]), int(ring_p[(k + 1) % n])}
            if not corners <= set(loop):
                return None
            # the ring vertices must be straight-through points on the prism edges
            L_ = len(loop)
            for i, v in enumerate(loop):
                if v in corners:
                    p0, p1, p2 = P[loop[i - 1]], P[v], P[loop[(i + 1) % L_]]
                    if np.linalg.norm(np.cross(p1 - p0, p2 - p0)) > eps * np.linalg.norm(p2 - p0):
                        return None
            poly = [v for v in loop if v not in corners]
            # 2D frame in the face plane: u along the channel, w along the face; u x w = outward normal
            nrm = np.cross(P[grp[:, 1]] - P[grp[:, 0]], P[grp[:, 2]] - P[grp[:, 0]]).sum(axis=0)
            u = np.eye(3)[a]
            w = np.cross(nrm / np.linalg.norm(nrm), u)
            xy = np.stack([P[poly] @ u, P[poly] @ w], axis=1)
            tri2 = np.asarray(m3d.triangulate([xy]), dtype=np.int64)
            if len(tri2) != len(poly) - 2:
                return None
            new = np.asarray(poly)[tri2]
            nn = np.cross(P[new[:, 1]] - P[new[:, 0]], P[new[:, 2]] - P[new[:, 0]])
            if np.any(nn @ nrm <= 0) or abs(np.linalg.norm(nn.sum(axis=0)) - np.linalg.norm(nrm)) > 1e-9 * np.linalg.norm(nrm):
                return None                               # orientation or area changed
            out.append(new)
        new = np.concatenate(out)
        side = (new >= nv).astype(np.int64)
        merged.append(np.stack([side, new - nv * side], axis=-1))
        drops_p.append(tp)
        drops_m.append(tm)
    return WallMerge(drop_plus=tuple(drops_p), drop_minus=tuple(drops_m), faces=tuple(merged))


# --------------------------------------------------------------------------- tiling


@dataclass
class Tiling:
    """A welded copy of the unit cell's core in a set of cells (lattice frame)."""

    vertices: np.ndarray
    faces: np.ndarray          # core faces (+ caps when requested)
    cell_of_face: np.ndarray   # cell row (into ``cells``) of each core face, -1 for caps
    open_walls: np.ndarray     # (W,) rows: wall key of walls used by one cell only
    open_cell: np.ndarray      # (W,) cell row owning the open wall
    open_side: np.ndarray      # (W,) 1: the wall is on the cell's + side, 0: on its - side
    open_ring: np.ndarray      # (W, n) vertex ids of the open walls' rings (k order)


def _node(origin: np.ndarray, t: float, q: np.ndarray) -> np.ndarray:
    """Node positions origin + t*q, always with the same arithmetic so copies agree bit for bit."""
    return origin[None, :] + t * q.astype(np.float64)


def _merge_shared_walls(wm: WallMerge, ncore: int, wall_keys, vid, verts, faces, cell_of_face, open_ring):
    """Re-triangulate the channel sides across every wall shared by two tiled cells
    (:func:`wall_merge`); the shared walls' ring vertices are dropped, open walls keep theirs.
    Returns (verts, faces, cell_of_face, open_ring)."""
    keep = np.ones(len(faces), bool)
    new_f, new_c = [], []
    for ax in range(3):
        kp, km = wall_keys[:, 2 * ax + 1], wall_keys[:, 2 * ax]
        order = np.argsort(km)
        pos = np.minimum(np.searchsorted(km[order], kp), len(km) - 1)
        cell_b = order[pos]
        A = np.nonzero(km[cell_b] == kp)[0]            # cell A's + wall is cell B's - wall
        if len(A) == 0:
            continue
        Bc = cell_b[A]
        keep[(A[:, None] * ncore + wm.drop_plus[ax][None, :]).ravel()] = False
        keep[(Bc[:, None] * ncore + wm.drop_minus[ax][None, :]).ravel()] = False
        tf = wm.faces[ax]                               # (M, 3, 2): (0 = A / 1 = B, local index)
        owner = np.where(tf[None, :, :, 0] == 0, A[:, None, None], Bc[:, None, None])
        new_f.append(vid[owner, tf[None, :, :, 1]].reshape(-1, 3))
        new_c.append(np.repeat(A, len(tf)))
    if new_f:
        faces = np.concatenate([faces[keep]] + new_f)
        cell_of_face = np.concatenate([cell_of_face[keep]] + new_c)
        used_v = np.zeros(len(verts), bool)
        used_v[faces.reshape(-1)] = True
        used_v[open_ring.reshape(-1)] = True
        remap = np.cumsum(used_v) - 1
        verts = verts[used_v]
        faces = remap[faces]
        open_ring = remap[open_ring]
    return verts, faces, cell_of_face, open_ring


def tile_cells(cell: UnitCell, cells: np.ndarray, origin: np.ndarray, *, caps: bool = True,
               merge_shared: bool = False) -> Tiling:
    """Copy the cell core into ``cells`` ((N, 3) integer node indices, unique) and weld the copies.

    Ring vertices are identified by (axis, lower cell of the wall, k), so shared walls weld exactly.
    With ``caps`` the walls used by one cell only are closed by their disc: a closed solid.
    With ``merge_shared`` the channel sides are re-triangulated across every wall shared by two
    cells (:func:`wall_merge`): the same surface with about half the triangles, the shared walls'
    ring vertices dropped (open walls keep theirs).
    """
    cells = np.asarray(cells, dtype=np.int64)
    N, n, t = len(cells), cell.n, cell.t
    if N == 0:
        raise ValueError("no cells to tile")
    lo = cells.min(axis=0) - 1
    shape = cells.max(axis=0) - lo + 1
    G = int(np.prod(shape))
    rel = cells - lo

    def lin(q):
        return (q[:, 0] * shape[1] + q[:, 1]) * shape[2] + q[:, 2]

    nint = len(cell.interior)
    nv = len(cell.verts)
    vkey = np.empty((N, nv), np.int64)           # provisional keys: walls first, then interior vertices
    wall_keys = np.empty((N, 6), np.int64)
    for a in range(3):
        e = np.zeros(3, np.int64)
        e[a] = 1
        for side in (0, 1):
            w = 2 * a + side
            lower = rel - e if side == 0 else rel
            fid = a * G + lin(lower)
            wall_keys[:, w] = fid
            ring = cell.wall_ring(w)
            vkey[:, ring] = fid[:, None] * n + np.arange(n)[None, :]
    n_wall_keys = 3 * G * n
    vkey[:, cell.interior] = n_wall_keys + np.arange(N * nint, dtype=np.int64).reshape(N, nint)
    wmask = cell.wall_of >= 0
    used = np.zeros(n_wall_keys, bool)
    used[vkey[:, wmask].ravel()] = True
    compact = np.cumsum(used) - 1
    used_wall = np.flatnonzero(used)
    n_used_wall = len(used_wall)
    # compact ids: used wall keys -> 0..W-1 (in key order), interior -> W + running index
    vid = np.empty_like(vkey)
    vid[:, wmask] = compact[vkey[:, wmask]]
    vid[:, cell.interior] = n_used_wall + (vkey[:, cell.interior] - n_wall_keys)
    # positions
    verts = np.empty((n_used_wall + N * nint, 3))
    fid = used_wall // n
    k = used_wall % n
    a = fid // G
    q = np.stack(np.unravel_index(fid % G, tuple(shape)), axis=1) + lo      # lower cell (absolute)
    plus_ring = np.stack([cell.wall_ring(2 * ax + 1) for ax in range(3)])      # (3, n)
    verts[:n_used_wall] = _node(origin, t, q) + cell.verts[plus_ring[a, k]]
    verts[n_used_wall:] = (_node(origin, t, cells)[:, None, :] + cell.verts[cell.interior][None]).reshape(-1, 3)
    faces = vid[:, cell.core_faces].reshape(-1, 3)
    cell_of_face = np.repeat(np.arange(N), len(cell.core_faces))
    # open walls: keys used by exactly one cell
    flat = wall_keys.reshape(-1)
    counts = np.bincount(flat, minlength=3 * G)
    rows = np.flatnonzero(counts[flat] == 1)
    open_cell, open_wall_slot = rows // 6, rows % 6
    open_side = open_wall_slot % 2
    open_keys = flat[rows]
    ring_keys = open_keys[:, None] * n + np.arange(n)[None, :]
    open_ring = compact[ring_keys]
    if caps and len(rows):
        fan = cell.fan
        tris = open_ring[:, fan]                       # faces +axis
        tris[open_side == 0] = tris[open_side == 0][:, :, ::-1]
        faces = np.concatenate([faces, tris.reshape(-1, 3)])
        cell_of_face = np.concatenate([cell_of_face, np.full(len(rows) * (n - 2), -1)])
    wm = wall_merge(cell.r, cell.t, cell.n) if merge_shared else None
    if wm is not None:
        verts, faces, cell_of_face, open_ring = _merge_shared_walls(wm, len(cell.core_faces), wall_keys, vid, verts,
                                                                    faces, cell_of_face, open_ring)
    return Tiling(vertices=verts, faces=faces, cell_of_face=cell_of_face, open_walls=open_keys,
                  open_cell=open_cell, open_side=open_side, open_ring=open_ring)


# --------------------------------------------------------------------------- the negative, compactly


@dataclass
class NegativeCells:
    """The lattice negative as the cells it covers: exact, and a few bytes per cell.

    The negative of a tiled lattice is determined by its unit cell (r, t, n), the lattice frame and
    origin, and the set of cells: :meth:`mesh` tiles it (the same solid :func:`make_scaffold` would
    return with ``with_negative=True``). A fine lattice's negative has 10^7 triangles (hundreds of
    MB of STL) but 10^5 cells (a few hundred kB here).
    """

    settings: LatticeSettings
    cells: np.ndarray        # (N, 3) int node indices, lattice frame
    origin: np.ndarray       # (3,) lattice-frame mm of node (0, 0, 0)
    frame_axes: np.ndarray   # (3, 3) columns: lattice axes in world coordinates

    def mesh(self) -> trimesh.Trimesh:
        """The negative as a closed trimesh in the world frame (channels clipped to the cells)."""
        s = self.settings
        if s.kind != "cartesian":
            from mandible_scaffold.scaffold.tpms import tile_periodic, well_composed

            cells = np.asarray(self.cells, np.int64)
            lo = cells.min(axis=0)
            mask = np.zeros(tuple(cells.max(axis=0) - lo + 1), bool)
            mask[tuple((cells - lo).T)] = True
            til = tile_periodic(_tpms_cell(s)[0], np.argwhere(well_composed(mask)) + lo,
                                np.asarray(self.origin, float), caps=True)
        else:
            cell = unit_cell(s.radius_mm, s.spacing_mm, s.segments)
            til = tile_cells(cell, np.asarray(self.cells, np.int64), np.asarray(self.origin, float), caps=True)
        import trimesh

        R = np.asarray(self.frame_axes, float)
        V = til.vertices @ R.T if not np.array_equal(R, np.eye(3)) else til.vertices
        return trimesh.Trimesh(V, til.faces, process=False)

    @property
    def volume_mm3(self) -> float:
        s = self.settings
        if s.kind != "cartesian":
            return len(self.cells) * _tpms_cell(s)[0].volume
        return len(self.cells) * unit_cell(s.radius_mm, s.spacing_mm, s.segments).volume

    def save(self, path) -> None:
        """Write as ``.npz`` (numpy arrays; settings as JSON), atomically and byte-reproducibly."""
        import json

        from mandible_scaffold.meshqa import write_npz

        write_npz(path, {"cells": np.asarray(self.cells, np.int32), "origin_mm": np.asarray(self.origin, np.float64),
                         "frame_axes": np.asarray(self.frame_axes, np.float64),
                         "settings_json": np.frombuffer(json.dumps(self.settings.design_dump(),
                                                                   sort_keys=True).encode(), np.uint8)})

    @classmethod
    def load(cls, path) -> "NegativeCells":
        """Read a file written by :meth:`save` (``np.load`` reads it too)."""
        import json

        try:
            with np.load(path, allow_pickle=False) as z:
                settings = LatticeSettings.model_validate(json.loads(bytes(z["settings_json"]).decode()))
                return cls(settings=settings, cells=z["cells"].astype(np.int64), origin=z["origin_mm"],
                           frame_axes=z["frame_axes"])
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a lattice negative file written by the scaffold stage ({exc})") from None


# --------------------------------------------------------------------------- frames, cells, estimates


def winding_number(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 500_000) -> np.ndarray:
    """Generalised winding number of a closed mesh at ``points`` (1 inside, 0 outside).

    Sum of the triangles' signed solid angles (Van Oosterom & Strackee 1983) over 4 pi; robust for
    points away from the surface (no ray degeneracies), vectorised over triangles.
    """
    points = np.atleast_2d(np.asarray(points, float))
    tri = np.asarray(vertices, float)[np.asarray(faces)]
    out = np.zeros(len(points))
    step = max(1, chunk // max(len(tri), 1))
    for s in range(0, len(points), step):
        p = points[s:s + step]
        a = tri[None, :, 0, :] - p[:, None, :]
        b = tri[None, :, 1, :] - p[:, None, :]
        c = tri[None, :, 2, :] - p[:, None, :]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("pti,pti->pt", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pti,pti->pt", a, b) * lc + np.einsum("pti,pti->pt", b, c) * la
               + np.einsum("pti,pti->pt", c, a) * lb)
        out[s:s + step] = 2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * np.pi)
    return out


def lattice_rotation(settings: LatticeSettings, prosthesis: Optional[trimesh.Trimesh] = None) -> np.ndarray:
    """3x3 matrix whose columns are the lattice axes in world coordinates (right-handed)."""
    if settings.frame == "world":
        return np.eye(3)
    if settings.frame == "rotation":
        from scipy.spatial.transform import Rotation

        return Rotation.from_euler("xyz", settings.rotation_deg, degrees=True).as_matrix()
    if prosthesis is None:
        raise ConfigError("lattice.frame 'principal' needs the prosthesis (its principal axes of inertia); "
                          "use make_scaffold, or frame 'world' / 'rotation' for a bare negative")
    if not hasattr(prosthesis, "principal_inertia_vectors"):     # arrays: trimesh's inertia all the same
        import trimesh

        prosthesis = trimesh.Trimesh(*_mesh_arrays(prosthesis, "prosthesis"), process=False)
    vecs = np.asarray(prosthesis.principal_inertia_vectors, float)   # rows, ascending moments
    R = vecs.T.copy()
    if np.linalg.det(R) < 0:
        R[:, 2] *= -1
    return R


def _cell_range(lo: np.ndarray, hi: np.ndarray, origin: np.ndarray, t: float, margin: float):
    """Integer node indices of the cells whose box (grown by margin) meets [lo, hi]."""
    i0 = np.floor((lo - margin - origin) / t + 0.5).astype(np.int64)
    i1 = np.floor((hi + margin - origin) / t + 0.5).astype(np.int64)
    return i0, i1


def triangles_meet_boxes(tri: np.ndarray, centre: np.ndarray, half: float) -> np.ndarray:
    """(m,) bool: does triangle ``tri[i]`` (m, 3, 3) meet the axis-aligned cube of half-width ``half``
    centred on ``centre[i]`` (m, 3)? Separating-axis test (Akenine-Möller): the box's three axes,
    the triangle's normal and the nine edge × axis cross products; touching counts as meeting.
    A degenerate triangle is tested by its bounding box alone (conservative)."""
    v = tri - centre[:, None, :]
    meet = (v.min(axis=1) <= half).all(axis=1) & (v.max(axis=1) >= -half).all(axis=1)
    e = (v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2])
    nrm = np.cross(e[0], e[1])
    meet &= np.abs(np.einsum("ij,ij->i", nrm, v[:, 0])) <= half * np.abs(nrm).sum(axis=1)
    for edge in e:
        for axis in range(3):
            a = np.zeros_like(edge)          # edge x unit(axis), written out
            a[:, (axis + 1) % 3] = edge[:, (axis + 2) % 3]
            a[:, (axis + 2) % 3] = -edge[:, (axis + 1) % 3]
            proj = np.einsum("mkj,mj->mk", v, a)
            reach = half * np.abs(a).sum(axis=1)
            meet &= (proj.min(axis=1) <= reach) & (proj.max(axis=1) >= -reach)
    return meet


def _surface_cell_mask(tri: np.ndarray, origin: np.ndarray, t: float, margin: float, i0: np.ndarray,
                       shape, pairs_per_chunk: int = 400_000) -> np.ndarray:
    """Cells (grid ``shape`` from cell ``i0``) whose box grown by ``margin`` meets a triangle of ``tri``.

    Candidates are the cells of each triangle's bounding box (grown by ``margin``). A triangle whose
    only candidate is one cell lies inside that cell's box, so it meets it: marked without a test
    (on the sample prosthesis about half of the triangles). Each (triangle, cell) pair of the others
    is decided by :func:`triangles_meet_boxes`. The result depends on the surface, not on how it is
    triangulated: a long triangle across the lattice's diagonal marks only the cells it passes
    through, not its whole bounding box."""
    surf = np.zeros(tuple(shape), bool)
    tlo = np.floor((tri.min(axis=1) - margin - origin) / t + 0.5).astype(np.int64) - i0
    thi = np.floor((tri.max(axis=1) + margin - origin) / t + 0.5).astype(np.int64) - i0
    span = thi - tlo + 1
    count = span.prod(axis=1)
    one = count == 1
    surf[tuple(tlo[one].T)] = True
    multi = np.flatnonzero(~one)
    tri, tlo, span, count = tri[multi], tlo[multi], span[multi], count[multi]
    ends = np.cumsum(count)
    start = 0
    while start < len(tri):
        stop = max(int(np.searchsorted(ends, ends[start] - count[start] + pairs_per_chunk, side="right")), start + 1)
        idx = np.arange(start, stop)
        c = count[idx]
        which = np.repeat(idx, c)
        k = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        sy, sz = span[which, 1], span[which, 2]
        q = tlo[which] + np.stack([k // (sy * sz), (k // sz) % sy, k % sz], axis=1)
        todo = ~surf[q[:, 0], q[:, 1], q[:, 2]]          # a cell already marked needs no second test
        which, q = which[todo], q[todo]
        hit = triangles_meet_boxes(tri[which], origin + (q + i0) * t, 0.5 * t + margin)
        q = q[hit]
        surf[q[:, 0], q[:, 1], q[:, 2]] = True
        start = stop
    return surf


def surface_cell_grid(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, t: float) -> dict:
    """The cell grid around a closed mesh given in the lattice frame and its surface cells: the cell's
    box grown by ``LATTICE_CELL_MARGIN_REL * t`` meets a surface triangle (:func:`_surface_cell_mask`).
    Returns ``{"offset": (3,) index of grid cell 0, "shape": (3,), "surface": bool grid}``; the grid
    has one layer of outside cells all round. :func:`classify_cells` adds the interior."""
    margin = tol.LATTICE_CELL_MARGIN_REL * t
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    i0, i1 = _cell_range(lo, hi, origin, t, margin)
    i0, i1 = i0 - 1, i1 + 1                       # one layer of outside cells all round
    shape = i1 - i0 + 1
    return {"offset": i0, "shape": shape, "surface": _surface_cell_mask(vertices[faces], origin, t, margin, i0, shape)}


def classify_cells(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, t: float,
                   manifold: Optional[m3d.Manifold] = None, grid: Optional[dict] = None) -> dict:
    """Surface and interior cells of a closed mesh given in the lattice frame.

    Surface cells: :func:`surface_cell_grid` (``grid``, when already computed for these arguments).
    Every other cell's grown box misses the surface, so its node is more than t/2 from it and the
    mesh's winding number there is exactly 0 (outside, or in a cavity) or 1 (inside): manifold3d's
    ``winding_number`` of ``manifold`` (the mesh as a Manifold in the lattice frame; built from
    ``vertices``/``faces`` when not given) at the nodes inside the mesh's bounding box decides each
    cell on its own, with no labelling of regions (scipy.ndimage: 0.3 s to import).
    """
    if grid is None:
        grid = surface_cell_grid(vertices, faces, origin, t)
    i0, shape, surf = grid["offset"], grid["shape"], grid["surface"]
    q = np.argwhere(~surf)
    nodes = _node(origin, t, q + i0)
    in_box = np.all((nodes > vertices.min(axis=0)) & (nodes < vertices.max(axis=0)), axis=1)
    q, nodes = q[in_box], nodes[in_box]
    interior = np.zeros(tuple(shape), bool)
    if len(q):
        man = manifold if manifold is not None else _to_manifold(vertices, faces, error=InputError)
        inside = np.asarray(man.winding_number(np.ascontiguousarray(nodes)), np.int64) != 0
        interior[tuple(q[inside].T)] = True
    return {"offset": i0, "shape": shape, "surface": surf, "interior": interior,
            "surface_cells": np.argwhere(surf) + i0, "interior_cells": np.argwhere(interior) + i0}


def _estimate(cell: UnitCell, n_surface: int, n_interior: int, prosthesis_faces: int, n_open_walls: int,
              surface_mask: Optional[np.ndarray] = None, interior_mask: Optional[np.ndarray] = None) -> dict:
    """Triangle counts before building: the (unmerged) negative and scaffold bounds of the budget,
    and, given the cell masks, the tilings as :func:`make_scaffold` builds them (walls merged)."""
    core = len(cell.core_faces)
    neg = (n_surface + n_interior) * core + n_open_walls * (cell.n - 2)
    scaffold = (n_surface + n_interior) * core + prosthesis_faces
    out = {"cells_surface": int(n_surface), "cells_interior": int(n_interior), "core_triangles": int(core),
           "negative_triangles": int(neg), "scaffold_triangles": int(scaffold)}
    if surface_mask is not None and interior_mask is not None:
        wm = wall_merge(cell.r, cell.t, cell.n)
        save = [0, 0, 0] if wm is None else [len(wm.drop_plus[a]) + len(wm.drop_minus[a]) - len(wm.faces[a])
                                             for a in range(3)]

        def merged(mask):
            shared = sum(int(np.count_nonzero(mask[tuple(slice(1, None) if d == a else slice(None) for d in range(3))]
                                              & mask[tuple(slice(None, -1) if d == a else slice(None)
                                                           for d in range(3))])) * save[a] for a in range(3))
            return int(np.count_nonzero(mask)) * core - shared

        boolean = merged(surface_mask) + _open_wall_count(surface_mask) * (cell.n - 2)
        inner = merged(interior_mask)
        # about half of each surface cell's channels lie inside the prosthesis (the surface splits
        # the cells it crosses), plus the prosthesis surface between the channels
        out.update(boolean_negative_triangles=int(boolean), interior_triangles=int(inner),
                   scaffold_triangles_expected=int(inner + tol.LATTICE_SURFACE_CELL_INSIDE * boolean
                                                   + prosthesis_faces))
    return out


def estimate_memory(est: dict, cell: UnitCell, with_negative: bool = False) -> dict:
    """Peak resident memory of :func:`make_scaffold` plus the scaffold stage's QA and STL writing,
    estimated from the cell counts (:func:`_estimate` with masks), before anything is built.

    Two phases, whichever is bigger: the Boolean (the tiled surface-cell negative as arrays and as a
    manifold3d mesh, the prosthesis and the result: ``LATTICE_MEM_BOOLEAN_BYTES`` per negative
    triangle) and the assembly with QA (the scaffold's arrays, the interior tiling, the shells and
    the QA's edge sort: ``LATTICE_MEM_SCAFFOLD_BYTES`` per scaffold triangle), on top of the
    interpreter with its libraries (``LATTICE_MEM_BASE_MB``). A full mesh negative adds its own
    tiling (``LATTICE_MEM_NEGATIVE_BYTES`` per triangle). Returns MB figures and the inputs.
    """
    b_tri = est.get("boolean_negative_triangles", est["negative_triangles"])
    s_tri = est.get("scaffold_triangles_expected", est["scaffold_triangles"])
    boolean = tol.LATTICE_MEM_BOOLEAN_BYTES * b_tri / 1e6
    assemble = tol.LATTICE_MEM_SCAFFOLD_BYTES * s_tri / 1e6
    negative = tol.LATTICE_MEM_NEGATIVE_BYTES * est["negative_triangles"] / 1e6 if with_negative else 0.0
    peak = tol.LATTICE_MEM_BASE_MB + max(boolean, assemble + negative)
    return {"peak_mb": round(peak), "base_mb": tol.LATTICE_MEM_BASE_MB, "boolean_mb": round(boolean),
            "assemble_qa_mb": round(assemble), "negative_mesh_mb": round(negative),
            "boolean_negative_triangles": int(b_tri), "scaffold_triangles_expected": int(s_tri)}


def _check_memory(mem: dict, limit_gb: Optional[float], source: str, s: LatticeSettings, est: dict) -> None:
    if limit_gb is None or mem["peak_mb"] <= 1000.0 * limit_gb:
        return
    cells = est["cells_surface"] + est["cells_interior"]
    raise ConfigError(
        f"lattice r = {s.radius_mm} mm, t = {s.spacing_mm} mm, n = {s.segments}: the scaffold stage would need about "
        f"{mem['peak_mb'] / 1000:.1f} GB of memory ({cells:,} cells, about {mem['scaffold_triangles_expected']:,} "
        f"scaffold triangles; Boolean phase {mem['boolean_mb'] / 1000:.1f} GB, assembly and QA "
        f"{mem['assemble_qa_mb'] / 1000:.1f} GB), above the limit of {limit_gb:g} GB ({source}). Use a larger "
        f"spacing_mm (memory scales about as 1/t^3 at a fixed r/t), fewer segments (now {s.segments}; about linear), "
        f"or raise {source} if the machine has the memory")


def _open_wall_count(mask_cells: np.ndarray) -> int:
    """Walls of a set of cells (3D bool mask) not shared with another cell of the set."""
    m = np.pad(mask_cells, 1)
    return int(sum(np.count_nonzero(m != np.roll(m, 1, axis=a)) for a in range(3)))


def estimate_triangles(bounds_min, bounds_max, settings: SettingsLike,
                       prosthesis: Optional[trimesh.Trimesh] = None) -> dict:
    """Triangles of the negative and of the scaffold, before building anything.

    Exact for the negative (cells x core triangles + wall discs); for the scaffold an upper-bound
    style estimate: all cells' cores plus the prosthesis surface. Without a prosthesis, every cell
    meeting the box counts (as :func:`build_negative`); with one, only the cells meeting it.
    Bounds are in the lattice frame.
    """
    s = parse_lattice(settings)
    cell = unit_cell(s.radius_mm, s.spacing_mm, s.segments)
    lo, hi = np.asarray(bounds_min, float), np.asarray(bounds_max, float)
    origin = np.asarray(s.origin_mm if s.origin_mm is not None else 0.5 * (lo + hi), float)
    if prosthesis is None:
        i0, i1 = _cell_range(lo, hi, origin, s.spacing_mm, tol.LATTICE_CELL_MARGIN_REL * s.spacing_mm)
        dims = i1 - i0 + 1
        n_cells = int(np.prod(dims))
        open_walls = 2 * int(dims[0] * dims[1] + dims[1] * dims[2] + dims[0] * dims[2])
        est = _estimate(cell, n_cells, 0, 0, open_walls)
        est["scaffold_triangles"] = est["negative_triangles"]
        return est
    R = lattice_rotation(s, prosthesis)
    V = np.asarray(prosthesis.vertices, float) @ R
    cls = classify_cells(V, np.asarray(prosthesis.faces), origin, s.spacing_mm)
    return _estimate(cell, len(cls["surface_cells"]), len(cls["interior_cells"]), len(prosthesis.faces),
                     _open_wall_count(cls["surface"] | cls["interior"]), cls["surface"], cls["interior"])


def _check_budget(est: dict, s: LatticeSettings) -> None:
    worst = max(est["negative_triangles"], est["scaffold_triangles"])
    if worst > s.max_triangles:
        raise ConfigError(
            f"lattice: the {'negative' if est['negative_triangles'] >= est['scaffold_triangles'] else 'scaffold'} "
            f"would have about {worst:,} triangles ({est['cells_surface'] + est['cells_interior']:,} cells x "
            f"{est['core_triangles']} per cell), above lattice.max_triangles = {s.max_triangles:,}. Use a larger "
            f"spacing_mm (cells scale as 1/t^3; now {s.spacing_mm}), fewer segments (now {s.segments}; triangles "
            f"per cell scale about linearly), or raise max_triangles if the machine has the memory "
            f"(about 250 bytes per triangle)")


# --------------------------------------------------------------------------- negatives


def build_negative(bounds_min, bounds_max, settings: SettingsLike) -> trimesh.Trimesh:
    """The lattice negative (union of all channels) over every cell meeting the box, by tiling.

    ``bounds`` and ``origin_mm`` are in the lattice frame; with frame 'rotation' the result is
    turned into the world frame. The solid is the union of the channels clipped to the box of cells
    (the cells' outer walls closed by the channel discs); it covers the box with a margin.
    """
    s = parse_lattice(settings)
    t = s.spacing_mm
    lo, hi = np.asarray(bounds_min, float), np.asarray(bounds_max, float)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ConfigError(f"build_negative: bounds_min {lo.tolist()} must be below bounds_max {hi.tolist()} on every axis")
    est = estimate_triangles(lo, hi, s)
    _check_budget(est, s)
    origin = np.asarray(s.origin_mm if s.origin_mm is not None else 0.5 * (lo + hi), float)
    cell = unit_cell(s.radius_mm, t, s.segments)
    i0, i1 = _cell_range(lo, hi, origin, t, tol.LATTICE_CELL_MARGIN_REL * t)
    cells = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(i0, i1)], indexing="ij"), -1).reshape(-1, 3)
    til = tile_cells(cell, cells, origin, caps=True)
    V = til.vertices @ lattice_rotation(s).T if s.frame == "rotation" else til.vertices
    import trimesh

    return trimesh.Trimesh(V, til.faces, process=False)


def plain_prisms(i0, i1, origin, settings: LatticeSettings) -> list[m3d.Manifold]:
    """The long channels of the plain method over the cells i0..i1 (lattice frame), as Manifolds."""
    t, r, n = settings.spacing_mm, settings.radius_mm, settings.segments
    i0, i1 = np.asarray(i0), np.asarray(i1)
    out = []
    for a in range(3):
        B, C = (a + 1) % 3, (a + 2) % 3
        lo_a = origin[a] + t * (i0[a] - 0.5)
        hi_a = origin[a] + t * (i1[a] + 0.5)
        for jb in range(i0[B], i1[B] + 1):
            for jc in range(i0[C], i1[C] + 1):
                V, F = prism_mesh(a, r, n, lo_a, hi_a, (origin[B] + t * jb, origin[C] + t * jc))
                out.append(_to_manifold(V, F))
    return out


def build_negative_plain(bounds_min, bounds_max, settings: SettingsLike) -> m3d.Manifold:
    """Reference: the same negative as :func:`build_negative` by one manifold3d batch union (slow)."""
    s = parse_lattice(settings)
    lo, hi = np.asarray(bounds_min, float), np.asarray(bounds_max, float)
    origin = np.asarray(s.origin_mm if s.origin_mm is not None else 0.5 * (lo + hi), float)
    i0, i1 = _cell_range(lo, hi, origin, s.spacing_mm, tol.LATTICE_CELL_MARGIN_REL * s.spacing_mm)
    return m3d.Manifold.batch_boolean(plain_prisms(i0, i1, origin, s), m3d.OpType.Add)


def make_scaffold_plain(prosthesis, settings: SettingsLike) -> m3d.Manifold:
    """Reference: prosthesis minus every long channel over its bounding box, one manifold3d batch
    subtraction (the plain method the tiling is measured against). World frame only."""
    s = parse_lattice(settings)
    if s.frame != "world":
        raise ConfigError("make_scaffold_plain supports frame 'world' only")
    V = np.asarray(prosthesis.vertices, float)
    lo, hi = V.min(axis=0), V.max(axis=0)
    origin = np.asarray(s.origin_mm if s.origin_mm is not None else 0.5 * (lo + hi), float)
    i0, i1 = _cell_range(lo, hi, origin, s.spacing_mm, tol.LATTICE_CELL_MARGIN_REL * s.spacing_mm)
    pm = _to_manifold(V, prosthesis.faces)
    return m3d.Manifold.batch_boolean([pm] + plain_prisms(i0, i1, origin, s), m3d.OpType.Subtract)


# --------------------------------------------------------------------------- scaffold


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser: a well-mixed 64-bit hash of 64-bit words."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def _hash_rows(X: np.ndarray) -> np.ndarray:
    b = (np.ascontiguousarray(X, dtype=np.float64) + 0.0).view(np.uint64).reshape(-1, 3)
    with np.errstate(over="ignore"):
        h = _mix64(b[:, 0] + np.uint64(0x9E3779B97F4A7C15))
        h = _mix64(h ^ b[:, 1])
        return _mix64(h ^ b[:, 2])


def match_rows(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """For each row of B, the index of a bit-identical row of A, or -1."""
    ha, hb = _hash_rows(A), _hash_rows(B)
    order = np.argsort(ha, kind="stable")
    hs = ha[order]
    pos = np.searchsorted(hs, hb)
    pos = np.minimum(pos, len(hs) - 1)
    cand = order[pos]
    ok = (hs[pos] == hb) & np.all(A[cand] == B, axis=1)
    return np.where(ok, cand, -1)


def _glue_interior(S_v, S_f, inner: Tiling, n: int):
    """Weld the inside-out interior tiling onto the Boolean result along the interface discs.

    Returns (vertices, faces, n_result_faces, interior_vertex_map, interface_result_vertex) or None
    when the interface rings are not found intact in the Boolean result.
    """
    ring_pos = inner.vertices[inner.open_ring.reshape(-1)]
    found = match_rows(S_v, ring_pos)
    if np.any(found < 0):
        return None
    wall_of_v = np.full(len(S_v), -1, np.int64)
    wall_of_v[found] = np.repeat(np.arange(len(inner.open_ring)), n)
    w = wall_of_v[S_f]
    disc = (w[:, 0] >= 0) & (w[:, 0] == w[:, 1]) & (w[:, 1] == w[:, 2])
    if disc.sum() != len(inner.open_ring) * (n - 2):
        return None
    keep_f = S_f[~disc]
    vmap = np.full(len(inner.vertices), -1, np.int64)
    vmap[inner.open_ring.reshape(-1)] = found
    free = vmap < 0
    vmap[free] = len(S_v) + np.arange(int(free.sum()))
    verts = np.concatenate([S_v, inner.vertices[free]])
    inner_f = vmap[inner.faces[:, ::-1]]          # inside out: pore walls face the pore
    faces = np.concatenate([keep_f, inner_f])
    return verts, faces, len(keep_f), found.reshape(-1, n)


def _shells(verts, faces, n_result_faces, inner: Optional[Tiling], inner_cluster, iface_vertices, cell: UnitCell):
    """Label the surface shells; signed volume per shell."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nres = n_result_faces
    rf = faces[:nres]
    nv_res = int(rf.max()) + 1 if nres else 0
    if nres:
        g = coo_matrix((np.ones(2 * nres, np.int8), (np.concatenate([rf[:, 0], rf[:, 1]]),
                                                     np.concatenate([rf[:, 1], rf[:, 2]]))), shape=(nv_res, nv_res))
        # weak components of the directed edge graph: the undirected components, without scipy
        # first symmetrising millions of edges
        n_res_comp, vlab = connected_components(g.tocsr(), directed=True, connection="weak")
    else:
        n_res_comp, vlab = 0, np.zeros(0, np.int64)
    n_cl = int(inner_cluster.max()) + 1 if inner is not None and len(inner_cluster) else 0
    # union-find over result components and interior clusters via the interface walls
    if inner is not None and n_cl:
        a = vlab[iface_vertices[:, 0]]
        b = n_res_comp + inner_cluster[inner.open_cell]
        m = n_res_comp + n_cl
        n_sh, lab2 = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m)), directed=False)
    else:
        n_sh, lab2 = n_res_comp, np.arange(n_res_comp)
    face_shell = np.empty(len(faces), np.int64)
    if nres:
        face_shell[:nres] = lab2[vlab[rf[:, 0]]]
    vol = np.zeros(n_sh)
    c = verts.mean(axis=0)
    for s in range(0, nres, 2_000_000):
        f = rf[s:s + 2_000_000]
        a_, b_, d_ = (verts[f[:, i]] - c for i in range(3))
        vol += np.bincount(face_shell[s:s + len(f)], weights=np.einsum("ij,ij->i", a_, np.cross(b_, d_)) / 6.0,
                           minlength=n_sh)
    if inner is not None and n_cl:
        cl_of_cell = inner_cluster
        face_shell[nres:] = lab2[n_res_comp + cl_of_cell[inner.cell_of_face]]
        # each interior cell adds minus the core's (translation invariant) volume term
        vol += np.bincount(lab2[n_res_comp + cl_of_cell], weights=np.full(len(cl_of_cell), -cell.core_volume_term),
                           minlength=n_sh)
    return face_shell, vol


def _sliver_voids(verts, faces, face_shell, shell_vol, cavity_ids) -> np.ndarray:
    """Cavity shells that are slivers, not pores: mean thickness 3|V|/A below
    ``tol.LATTICE_SLIVER_THICKNESS_MM``. Where a channel's wall nearly grazes the prosthesis'
    surface the subtraction can leave a closed pocket of 1e-4 mm^3, a few micrometres thick; whether
    it appears depends on the CPU's floating point (seen on one machine and not on another with the
    same package versions). An enclosed pore of the lattice is as thick as a channel.
    """
    if not len(cavity_ids):
        return cavity_ids
    on = np.isin(face_shell, cavity_ids)
    tri = verts[faces[on]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    shell_area = np.bincount(face_shell[on], weights=area, minlength=len(shell_vol))[cavity_ids]
    thickness = 3.0 * np.abs(shell_vol[cavity_ids]) / np.maximum(shell_area, 1e-300)
    return cavity_ids[thickness < tol.LATTICE_SLIVER_THICKNESS_MM]


def _prosthesis_shells(pm: m3d.Manifold) -> tuple[int, int]:
    parts = shells(pm)
    vols = [p.volume() for p in parts]
    return sum(v > 0 for v in vols), sum(v <= 0 for v in vols)


class _Laps:
    """Stage timings of :func:`make_scaffold` (seconds, rounded like the report's)."""

    def __init__(self):
        self.start = time.perf_counter()
        self.timings: dict[str, float] = {}
        self.t0 = self.start

    def lap(self, key: str) -> None:
        self.timings[key] = round(time.perf_counter() - self.t0, 4)
        self.t0 = time.perf_counter()


def _mesh_arrays(mesh, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (n, 3) float64, faces (m, 3) int64)`` of a mesh given as a trimesh.Trimesh (or any
    object with ``vertices`` and ``faces``) or a ``(vertices, faces)`` pair; InputError otherwise."""
    try:
        V, F = (mesh.vertices, mesh.faces) if hasattr(mesh, "faces") else mesh
        V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    except (TypeError, ValueError):
        V = F = None
    if V is None or V.ndim != 2 or V.shape[1:] != (3,) or F.ndim != 2 or F.shape[1:] != (3,) or len(F) == 0:
        raise InputError(f"{name}: expected a non-empty triangle mesh (a trimesh.Trimesh or (vertices (n, 3), "
                         f"faces (m, 3))), got {type(mesh).__name__}")
    return V, F


@dataclass
class MeshArrays:
    """A scaffold as its arrays (``make_scaffold(..., as_arrays=True)``): ``vertices`` (n, 3) mm,
    ``faces`` (m, 3), outward; the same mesh the trimesh.Trimesh of the default return holds."""

    vertices: np.ndarray
    faces: np.ndarray


def _prepare(prosthesis, s: LatticeSettings, name: str, laps: _Laps, use_trimesh: bool = True) -> dict:
    """Check the prosthesis and place the lattice: its mesh arrays, Manifold and check record, the
    lattice frame R (columns: axes in world), the vertices in that frame and the node origin.
    ``use_trimesh``: :func:`checked_solid` also runs trimesh's ``is_volume`` (the same predicate as
    its own checks, a second implementation)."""
    Pv, Pf = _mesh_arrays(prosthesis, name)
    laps.t0 = time.perf_counter()
    pm, p_info = checked_solid(Pv, Pf, name, use_trimesh=use_trimesh)
    laps.lap("check_prosthesis")
    R = lattice_rotation(s, prosthesis)
    rotated = not np.array_equal(R, np.eye(3))
    Lv = Pv @ R if rotated else Pv
    lo, hi = Lv.min(axis=0), Lv.max(axis=0)
    origin = np.asarray(s.origin_mm if s.origin_mm is not None else 0.5 * (lo + hi), float)
    return {"Pv": Pv, "Pf": Pf, "pm": pm, "p_info": p_info, "R": R, "rotated": rotated, "Lv": Lv, "origin": origin}


def _memory_limit(s: LatticeSettings, memory_limit_gb, memory_limit_source) -> tuple:
    return (memory_limit_gb, memory_limit_source) if memory_limit_gb is not None else (
        s.max_memory_gb, "lattice.max_memory_gb")


def _subtract_surface_cells(Lm: m3d.Manifold, tiled, what: str, name: str, laps):
    """The one Boolean of a tiled lattice: ``Lm`` minus the tiled surface cells (``tiled``, a mesh
    with ``vertices``/``faces``), the negative checked first. Returns ``(S_v, S_f, r_info, n_info)``."""
    laps.lap("tile_surface")
    nm = _to_manifold(tiled.vertices, tiled.faces)
    n_info = check_manifold(nm, tiled.vertices, what)
    laps.lap("check_negative")
    S_v, S_f, r_info = _subtract(Lm, nm, name)
    laps.lap("boolean")
    return S_v, S_f, r_info, n_info


class _BooleanJob:
    """The one Boolean of a tiled lattice (``Lm`` minus the tiled surface cells, the negative checked
    first, as :func:`_subtract_surface_cells`) in a worker thread, so the caller can go on
    meanwhile (import what the shells need; run the other half of a split Boolean).

    manifold3d releases the GIL while it ingests a mesh under an ``ExecutionContext``
    (``from_mesh``) and while ``status()`` evaluates a Boolean, so the two threads run on two cores
    when the machine has them. Use as a context manager: leaving it by an exception (a refusal
    raised in the main thread) cancels the context and joins the worker; :meth:`result` joins and
    re-raises the worker's exception (e.g. the negative's ``QAError``) in the caller. Only the
    worker touches ``Lm`` until :meth:`result` returns.
    """

    def __init__(self, Lm: m3d.Manifold, tiled, what: str, name: str, separate: bool = True):
        self._ctx = m3d.ExecutionContext()
        self._out = None
        self._exc: Optional[BaseException] = None
        self.timings: dict[str, float] = {}
        self._thread = threading.Thread(target=self._run, args=(Lm, tiled, what, name, separate),
                                        name="lattice-boolean")
        self._thread.start()

    def _run(self, Lm, tiled, what, name, separate) -> None:
        try:
            t0 = time.perf_counter()
            nm = _to_manifold(tiled.vertices, tiled.faces, ctx=self._ctx)
            n_info = check_manifold(nm, tiled.vertices, what)
            t1 = time.perf_counter()
            S_v, S_f, r_info = _subtract(Lm, nm, name, ctx=self._ctx, separate=separate)
            self.timings = {"check_negative": round(t1 - t0, 4), "boolean": round(time.perf_counter() - t1, 4)}
            self._out = (S_v, S_f, r_info, n_info)
        except BaseException as exc:        # handed to the caller by result()
            self._exc = exc

    def result(self) -> tuple:
        """``(S_v, S_f, r_info, n_info)`` as :func:`_subtract_surface_cells` returns them."""
        self._thread.join()
        if self._exc is not None:
            raise self._exc
        return self._out

    def __enter__(self) -> "_BooleanJob":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._ctx.cancel()
        self._thread.join()


def _subtract(Lm: m3d.Manifold, nm: m3d.Manifold, name: str, ctx=None, separate: bool = True):
    """``Lm - nm`` as float64 arrays, coincident float32 vertices moved apart (unless ``separate`` is
    False: a half to be joined first), and its check record. ``ctx``: evaluate under this
    ``m3d.ExecutionContext`` (cancellable; status() releases the GIL)."""
    res = Lm - nm
    if ctx is not None:
        res = res.with_context(ctx)
    if res.status() != m3d.Error.NoError:
        raise QAError(f"{name} − lattice negative: manifold3d subtraction failed ({res.status().name})")
    S_v, S_f = _from_manifold(res)
    # where a channel grazes the surface manifold3d can leave vertices nanometres apart (phantom_left
    # at r 0.25, t 0.8: three pairs 0.9-3.5 nm apart), which the STL would weld; only the Boolean
    # result holds such vertices (the interior tiling's sit on the lattice)
    S_v, moved = separate_float32_coincident(S_v, S_f) if separate else (S_v, 0)
    return S_v, S_f, {"triangles": int(res.num_tri()), "manifold_status": res.status().name,
                      "vertices_moved_apart": moved}


def _cartesian_interior(S_v, S_f, r_info, Lm, cell, cls, surf_cells, int_cells, origin, n, name, laps):
    """Weld the interior cells onto the Boolean result (or subtract all cells when the seam is not
    intact); returns the assembled mesh with what :func:`_shells` needs, the method and r_info."""
    method = "tiled unit cell + one Boolean on surface cells, interior cells tiled directly"
    glued = None
    inner = None
    if len(int_cells):
        inner = tile_cells(cell, int_cells, origin, caps=False, merge_shared=True)
        glued = _glue_interior(S_v, S_f, inner, n)
        if glued is None:   # seam not found intact: subtract the whole tiled negative instead
            method = "tiled unit cell + one Boolean on all cells (interior seam fallback)"
            allc = np.concatenate([surf_cells, int_cells])
            til_a = tile_cells(cell, allc, origin, caps=True, merge_shared=True)
            nm = _to_manifold(til_a.vertices, til_a.faces)
            check_manifold(nm, til_a.vertices, "lattice negative (all cells)")
            S_v, S_f, r_info = _subtract(Lm, nm, name)
            inner = None
    if glued is not None:
        verts, faces, n_res_faces, iface = glued
        from scipy import ndimage

        lab, _ = ndimage.label(cls["interior"])
        inner_cluster = lab[tuple((int_cells - cls["offset"]).T)] - 1
    else:
        verts, faces, n_res_faces, iface, inner_cluster = S_v, S_f, len(S_f), None, np.zeros(0, np.int64)
    laps.lap("assemble")
    return {"verts": verts, "faces": faces, "n_res_faces": n_res_faces, "iface": iface,
            "inner_cluster": inner_cluster, "inner": inner if glued is not None else None, "method": method,
            "r_info": r_info}


def _drop_shells(verts, faces, face_shell, shell_vol, p_solids: int):
    """Keep the ``p_solids`` largest solid shells; drop floating fragments and sliver voids.
    Returns (verts, faces, record of the shells)."""
    solid_ids = np.nonzero(shell_vol > 0)[0]
    cavity_ids = np.nonzero(shell_vol <= 0)[0]
    main = solid_ids[np.argsort(shell_vol[solid_ids])[::-1][:max(p_solids, 1)]]
    frag = np.setdiff1d(solid_ids, main)
    frag_vol = float(shell_vol[frag].sum())
    slivers = _sliver_voids(verts, faces, face_shell, shell_vol, cavity_ids)
    sliver_vol = float(-shell_vol[slivers].sum())
    cavity_ids = np.setdiff1d(cavity_ids, slivers)
    if len(frag) or len(slivers):
        is_frag = np.zeros(len(shell_vol), bool)
        is_frag[frag] = True
        is_frag[slivers] = True
        faces = faces[~is_frag[face_shell]]
        # drop the fragments' vertices, keeping the order (a mask and a running count, no sort)
        used = np.zeros(len(verts), bool)
        used[faces.ravel()] = True
        remap = np.cumsum(used) - 1
        verts = verts[used]
        faces = remap[faces]
    return verts, faces, {"solid_found": int(len(solid_ids)), "cavities": int(len(cavity_ids)),
                          "solid_kept": int(len(main)), "fragments": int(len(frag)), "fragments_volume_mm3": frag_vol,
                          "slivers": int(len(slivers)), "slivers_volume_mm3": sliver_vol,
                          "volume_kept_mm3": float(shell_vol.sum() - frag_vol + sliver_vol)}


def _final_solid(verts, faces, name: str, check_result: bool, laps: _Laps, as_arrays: bool = False,
                 volume: Optional[float] = None):
    """The scaffold trimesh (:class:`MeshArrays` with ``as_arrays``) and its check record (closedness
    left to the caller's QA without ``check_result``). ``volume``: the signed volume of these faces
    when known (the kept shells' sum), else computed."""
    if check_result:
        s_info = check_solid(verts, faces, f"scaffold of {name}", volume=volume)
    else:   # the caller's mesh QA checks closedness; the volume is still needed here
        s_info = {"triangles": int(len(faces)),
                  "volume_mm3": signed_volume(verts, faces) if volume is None else float(volume),
                  "checks": ["volume (closedness left to the caller's mesh QA)"]}
    laps.lap("check_scaffold")
    if as_arrays:
        return MeshArrays(verts, faces), s_info
    import trimesh

    return trimesh.Trimesh(verts, faces, process=False), s_info


def _common_report(s, prep, name, p_info, s_info, sh, p_solids, p_cavities, laps, lattice_words: str) -> tuple:
    """Volumes, shells, fragments and warnings shared by every kind; raises when nothing was removed."""
    vp, vs = p_info["volume_mm3"], s_info["volume_mm3"]
    removed = vp - vs
    if not removed > tol.LATTICE_VOLUME_REL_TOL * vp:
        raise QAError(f"the lattice negative misses {name} entirely (no material removed): the solid "
                      f"({np.ptp(prep['Lv'], axis=0).round(3).tolist()} mm) fits between the {lattice_words} (node at "
                      f"{prep['origin'].round(4).tolist()}); use a smaller spacing_mm or move origin_mm")
    enclosed = int(sh["cavities"] - p_cavities)
    warnings = []
    if enclosed > 0:
        warnings.append(f"{enclosed} enclosed pore(s) not connected to the outside")
    if sh["fragments"]:
        warnings.append(f"removed {sh['fragments']} floating fragment(s), {sh['fragments_volume_mm3']:.4g} mm^3")
    out = {"volume_prosthesis_mm3": vp, "volume_scaffold_mm3": vs, "porosity_mesh": removed / vp,
           "shells": {"solid_found": sh["solid_found"], "cavities": sh["cavities"], "solid_kept": sh["solid_kept"],
                      "prosthesis_solid": int(p_solids), "prosthesis_cavities": int(p_cavities)},
           "fragments_removed": sh["fragments"], "fragments_volume_mm3": sh["fragments_volume_mm3"],
           "sliver_voids_removed": sh["slivers"], "sliver_voids_volume_mm3": sh["slivers_volume_mm3"],
           "enclosed_pores": max(enclosed, 0), "all_pores_open": enclosed <= 0}
    return out, warnings


def make_scaffold(prosthesis, settings: SettingsLike, *, with_negative: Union[bool, str] = True,
                  name: str = "prosthesis", check_result: bool = True, memory_limit_gb: Optional[float] = None,
                  memory_limit_source: str = "memory_limit_gb", as_arrays: bool = False):
    """Scaffold = prosthesis − lattice negative; returns ``(scaffold, negative, report)``.

    ``negative``: with ``with_negative=True`` the tiled union of the channels over every cell
    meeting the prosthesis, in the world frame (a trimesh, as big as the scaffold or bigger); with
    ``"cells"`` the same solid as a :class:`NegativeCells` (its cell indices, a few bytes per cell;
    ``.mesh()`` builds it); None with False. ``report`` is JSON-ready: settings, frame, cell
    counts, triangle and memory estimates, volumes, shells, fragments removed, enclosed pores,
    timings. A TPMS ``lattice.kind`` goes to :func:`make_tpms_scaffold` (same arguments, same returns).

    ``check_result=False`` skips the final closed-solid check of the scaffold, for callers that
    run the full mesh QA on it anyway (the scaffold stage). Before anything big is built the peak
    memory is estimated (:func:`estimate_memory`) and, when above ``memory_limit_gb`` (default:
    ``lattice.max_memory_gb``, or no limit), refused with a :class:`ConfigError` that names the
    estimate, the limit (``memory_limit_source``) and what to change.

    ``prosthesis``: a trimesh.Trimesh or a ``(vertices, faces)`` pair. ``as_arrays``: the scaffold as
    :class:`MeshArrays` instead of a trimesh.Trimesh (the same arrays; a TPMS lattice then runs
    without importing trimesh, 0.5-0.9 s of a process's start).
    """
    s = parse_lattice(settings)
    if s.kind != "cartesian":
        return make_tpms_scaffold(prosthesis, s, with_negative=with_negative, name=name, check_result=check_result,
                                  memory_limit_gb=memory_limit_gb, memory_limit_source=memory_limit_source,
                                  as_arrays=as_arrays)
    laps = _Laps()
    r, t, n = s.radius_mm, s.spacing_mm, s.segments
    prep = _prepare(prosthesis, s, name, laps)
    Pf, pm, R, rotated, Lv, origin = (prep[k] for k in ("Pf", "pm", "R", "rotated", "Lv", "origin"))
    cell = unit_cell(r, t, n)
    laps.lap("unit_cell")
    Lm = _to_manifold(Lv, Pf) if rotated else pm
    cls = classify_cells(Lv, Pf, origin, t, manifold=Lm)
    surf_cells, int_cells = cls["surface_cells"], cls["interior_cells"]
    est = _estimate(cell, len(surf_cells), len(int_cells), len(Pf),
                    _open_wall_count(cls["surface"] | cls["interior"]), cls["surface"], cls["interior"])
    laps.lap("classify_cells")
    _check_budget(est, s)
    mem = estimate_memory(est, cell, with_negative=with_negative is True)
    _check_memory(mem, *_memory_limit(s, memory_limit_gb, memory_limit_source), s, est)

    # the Boolean part: surface cells only
    til_s = tile_cells(cell, surf_cells, origin, caps=True, merge_shared=True)
    S_v, S_f, r_info, n_info = _subtract_surface_cells(Lm, til_s, "lattice negative (surface cells)", name, laps)
    asm = _cartesian_interior(S_v, S_f, r_info, Lm, cell, cls, surf_cells, int_cells, origin, n, name, laps)
    verts, faces = asm["verts"], asm["faces"]
    face_shell, shell_vol = _shells(verts, faces, asm["n_res_faces"], asm["inner"], asm["inner_cluster"],
                                    asm["iface"], cell)
    p_solids, p_cavities = _prosthesis_shells(pm)
    verts, faces, sh = _drop_shells(verts, faces, face_shell, shell_vol, p_solids)
    if rotated:
        verts = verts @ R.T
    laps.lap("shells")
    scaffold, s_info = _final_solid(verts, faces, name, check_result, laps, as_arrays)
    negative = None
    allc = np.concatenate([surf_cells, int_cells]) if len(int_cells) else surf_cells
    neg_volume = len(allc) * cell.volume      # cells' solids have disjoint interiors
    if with_negative == "cells":
        negative = NegativeCells(settings=s, cells=np.ascontiguousarray(allc, np.int64), origin=origin,
                                 frame_axes=np.asarray(R, float))
    elif with_negative:
        negative = NegativeCells(settings=s, cells=allc, origin=origin, frame_axes=np.asarray(R, float)).mesh()
        laps.lap("negative")
    common, warnings = _common_report(s, prep, name, prep["p_info"], s_info, sh, p_solids, p_cavities, laps,
                                      f"channels (r = {r}, t = {t} mm)")
    report = {
        "method": asm["method"], "settings": s.design_dump(), "frame_axes": R.T.round(12).tolist(),
        "origin_lattice_mm": origin.tolist(),
        "unit_cell": {"triangles_core": int(len(cell.core_faces)), "pore_volume_mm3": cell.volume,
                      "pore_fraction": cell.volume / t ** 3},
        "cells": {"surface": int(len(surf_cells)), "interior": int(len(int_cells)),
                  "bounding_box": int(np.prod(cls["shape"] - 2))},
        "estimate": est, "memory_estimate": mem,
        "triangles": {"prosthesis": int(len(Pf)), "boolean_negative": int(len(til_s.faces)),
                      "negative": None if negative is None or isinstance(negative, NegativeCells) else int(len(negative.faces)),
                      "scaffold": int(len(faces))},
        **common, "volume_negative_mm3": neg_volume,
        "checks": {"prosthesis": prep["p_info"], "negative": n_info, "boolean_result": asm["r_info"],
                   "scaffold": s_info},
        "warnings": warnings, "timings_s": laps.timings, "total_s": round(time.perf_counter() - laps.start, 4)}
    return scaffold, negative, report


# --------------------------------------------------------------------------- TPMS kinds (#30)


def _tpms_cell(s: LatticeSettings):
    """The solved unit cell and its isovalue record, through the persistent cell cache
    (:mod:`mandible_scaffold.scaffold.cell_cache`: ``solve["cache"]`` says hit, miss or recomputed)."""
    from mandible_scaffold.scaffold import cell_cache

    return cell_cache.cell_for_settings(s)


def _tpms_surface(cell, grid: dict) -> tuple:
    """Surface cells made well-composed (:func:`tpms.well_composed`): ``(mask, (N, 3) indices, core
    triangles per cell, triangles of their tiling)``."""
    from mandible_scaffold.scaffold import tpms

    surf = tpms.well_composed(grid["surface"])
    surf_cells = np.argwhere(surf) + grid["offset"]
    core = int(np.count_nonzero(cell.wall_of_face < 0))
    caps = len(cell.faces) - core
    return surf, surf_cells, core, len(surf_cells) * core + _open_wall_count(surf) * caps // 6


def _tpms_estimate(core: int, boolean: int, n_surface: int, n_interior: int, n_prosthesis_faces: int) -> dict:
    """Triangle estimate (the same keys as the Cartesian :func:`_estimate`) from the core triangles
    per cell, the Boolean's negative triangles and the cell counts."""
    inner = n_interior * core
    return {"cells_surface": int(n_surface), "cells_interior": int(n_interior), "core_triangles": core,
            "negative_triangles": int(boolean + inner), "scaffold_triangles": int(boolean + inner + n_prosthesis_faces),
            "boolean_negative_triangles": int(boolean), "interior_triangles": int(inner),
            "scaffold_triangles_expected": int(inner + tol.LATTICE_SURFACE_CELL_INSIDE * boolean + n_prosthesis_faces)}


def _tpms_limits(s: LatticeSettings, cell, est: dict, mem: dict, limit_gb, source: str) -> None:
    worst = max(est["negative_triangles"], est["scaffold_triangles"])
    cells = est["cells_surface"] + est["cells_interior"]
    what = (f"lattice {s.kind} {s.tpms.form}, period {s.tpms.period_mm} mm ({cell.divisions} grid steps per period "
            f"for a chord tolerance of {cell.chord_tolerance_mm:.3g} mm, {est['core_triangles']} triangles per cell)")
    advice = ("Use a larger period_mm (cells scale as 1/a^3), a larger chord_tolerance_mm (triangles per cell scale "
              "about as 1/tolerance)")
    if worst > s.max_triangles:
        raise ConfigError(f"{what}: about {worst:,} triangles ({cells:,} cells), above lattice.max_triangles = "
                          f"{s.max_triangles:,}. {advice}, or raise max_triangles if the machine has the memory")
    if limit_gb is not None and mem["peak_mb"] > 1000.0 * limit_gb:
        raise ConfigError(f"{what}: the scaffold stage would need about {mem['peak_mb'] / 1000:.1f} GB of memory "
                          f"({cells:,} cells, about {mem['scaffold_triangles_expected']:,} scaffold triangles), above "
                          f"the limit of {limit_gb:g} GB ({source}). {advice}, or raise {source}")


def _interface_wall_faces(S_v, S_f, origin, a: float, surface_mask, interior_mask, offset) -> np.ndarray:
    """(F,) bool: faces of ``S_f`` lying in a wall between a surface cell and an interior cell.

    Such a wall is inside the prosthesis, away from its surface, so whatever of the Boolean result
    lies in it is the surface tiling's cap there. A face lies in the wall plane of axis ``ax`` when its
    three vertices share the plane's coordinate bit for bit (tiled copies compute it one way); the
    wall is found from the face's centroid. manifold3d may drop cap corners on a straight cube edge
    (seen on phantom_left), so the caps are found by where they lie, not by their triangles."""
    out = np.zeros(len(S_f), bool)
    shape = np.asarray(surface_mask.shape)
    for ax in range(3):
        # candidates first: faces whose three vertices lie near a wall of this axis (a superset of
        # the faces the test below keeps, since their corners all have the centroid's coordinate)
        w = (S_v[:, ax] - origin[ax]) / a + 0.5
        near = np.abs(w - np.rint(w)) < 1e-6
        cand = np.flatnonzero(near[S_f].all(axis=1))
        T = S_v[S_f[cand]]
        flat = (T[:, 0, ax] == T[:, 1, ax]) & (T[:, 1, ax] == T[:, 2, ax])
        cen = T[flat].mean(axis=1)
        x = (cen[:, ax] - origin[ax]) / a + 0.5
        k = np.rint(x)
        on = np.abs(x - k) < 1e-9
        idx = cand[flat][on]
        q = np.floor((cen[on] - origin) / a + 0.5).astype(np.int64)
        q[:, ax] = k[on].astype(np.int64)              # the upper cell; the lower one is q - e_ax
        lower = q.copy()
        lower[:, ax] -= 1
        hi, lo = q - offset, lower - offset
        ok = np.all((lo >= 0) & (hi < shape), axis=1)
        hi, lo, idx = hi[ok], lo[ok], idx[ok]
        s_hi, s_lo = surface_mask[tuple(hi.T)], surface_mask[tuple(lo.T)]
        i_hi, i_lo = interior_mask[tuple(hi.T)], interior_mask[tuple(lo.T)]
        out[idx[(s_hi & i_lo) | (s_lo & i_hi)]] = True
    return out


def _seam_paired(faces: np.ndarray, seam: np.ndarray) -> bool:
    """:func:`edges_paired` restricted to the edges with an end in ``seam`` ((n,) bool): every such
    directed edge once, and its reverse once."""
    sub = faces[seam[faces].any(axis=1)]
    a, b = sub.ravel(), sub[:, [1, 2, 0]].ravel()
    near = seam[a] | seam[b]
    a, b = a[near], b[near]
    if len(a) == 0:
        return True
    n = len(seam)
    key = 2 * (np.minimum(a, b) * n + np.maximum(a, b)) + (a > b)
    key.sort()
    even, odd = key[0::2], key[1::2]
    if len(even) != len(odd) or np.any(even & 1) or np.any(odd != even + 1):
        return False
    return bool(np.all(even[1:] > odd[:-1]))


def _glue_periodic(S_v, S_f, til_i, origin, a, surface_mask, interior_mask, offset):
    """Weld the inside-out interior tiling onto the Boolean result: the result's faces in the walls
    between surface and interior cells (the surface tiling's caps, :func:`_interface_wall_faces`)
    are removed and the interior tiling's open rims welded to the result's bit-identical vertices.
    None when the seam does not close (the caller subtracts all cells instead).

    The seam is checked where it can fail: the Boolean result is closed (manifold3d) and so is the
    tiling away from its cell walls, so every edge with no end at a removed cap or a wall vertex
    of the tiling is paired already; :func:`_seam_paired` tests the others."""
    cap = _interface_wall_faces(S_v, S_f, origin, a, surface_mask, interior_mask, offset)
    x = (til_i.vertices - origin) / a + 0.5
    on_wall = np.flatnonzero((np.abs(x - np.rint(x)) < 1e-6).any(axis=1))   # a superset of the rims
    vmap = np.full(len(til_i.vertices), -1, np.int64)
    vmap[on_wall] = match_rows(S_v, til_i.vertices[on_wall])
    free = vmap < 0
    vmap[free] = len(S_v) + np.arange(int(free.sum()))
    verts = np.concatenate([S_v, til_i.vertices[free]])
    faces = np.concatenate([S_f[~cap], vmap[til_i.faces[:, ::-1]]])   # inside out: pore walls face the pore
    seam = np.zeros(len(verts), bool)
    seam[S_f[cap].ravel()] = True
    seam[vmap[on_wall]] = True
    if not _seam_paired(faces, seam):
        return None
    used = np.zeros(len(verts), bool)              # cap corners and cap-only vertices drop out
    used[faces.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        verts, faces = verts[used], remap[faces]
    return verts, faces


def _face_volumes(X: np.ndarray, Y: np.ndarray, Z: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) signed volumes det[v0, v1, v2] / 6 of the tetrahedra from the origin of the coordinates
    ``X, Y, Z`` (V,) to the faces ``f`` (F, 3): the divergence theorem's terms, written out on
    coordinate columns (five times faster than ``einsum`` with ``np.cross`` on (F, 3) rows)."""
    f0, f1, f2 = (np.ascontiguousarray(f[:, i]) for i in range(3))
    x1, y1, z1, x2, y2, z2 = X[f1], Y[f1], Z[f1], X[f2], Y[f2], Z[f2]
    return (X[f0] * (y1 * z2 - z1 * y2) + Y[f0] * (z1 * x2 - x1 * z2) + Z[f0] * (x1 * y2 - y1 * x2)) / 6.0


def _mesh_shells(verts: np.ndarray, faces: np.ndarray):
    """Shell label of each face (connected through shared vertices) and each shell's signed volume
    (mm^3, relative to the vertex centroid: the same for a closed shell)."""
    n_sh, vlab = vertex_components(faces, len(verts))
    face_shell = vlab[faces[:, 0]]
    c = verts.mean(axis=0)
    X, Y, Z = (np.ascontiguousarray(verts[:, i]) - c[i] for i in range(3))
    vol = np.zeros(n_sh)
    for s in range(0, len(faces), 2_000_000):
        f = faces[s:s + 2_000_000]
        vol += np.bincount(face_shell[s:s + len(f)], weights=_face_volumes(X, Y, Z, f), minlength=n_sh)
    return face_shell, vol


def _tpms_assemble(S_v, S_f, r_info, Lm, cell, surf_cells, int_cells, til_i, surface, interior, offset, origin,
                   name, laps):
    """Boolean result plus the interior tiling ``til_i`` (or the all-cells fallback) as one mesh."""
    from mandible_scaffold.scaffold.tpms import tile_periodic

    method = "tiled TPMS unit cell + one Boolean on surface cells, interior cells tiled directly"
    glued = None
    if len(int_cells):
        glued = _glue_periodic(S_v, S_f, til_i, origin, cell.period, surface, interior, offset)
        if glued is None:
            method = "tiled TPMS unit cell + one Boolean on all cells (interior seam fallback)"
            til_a = tile_periodic(cell, np.concatenate([surf_cells, int_cells]), origin, caps=True)
            nm = _to_manifold(til_a.vertices, til_a.faces)
            check_manifold(nm, til_a.vertices, "TPMS lattice negative (all cells)")
            S_v, S_f, r_info = _subtract(Lm, nm, name)
    verts, faces = glued if glued is not None else (S_v, S_f)
    laps.lap("assemble")
    return verts, faces, method, r_info


def _split_plan(surf: np.ndarray, interior: np.ndarray, offset: np.ndarray, origin: np.ndarray, a: float):
    """Where the surface cells' Boolean splits in two (:func:`_split_boolean`), or None (too few
    columns). The plane x_ax = c lies ``LATTICE_BOOLEAN_SPLIT_AT`` into column k of the longest axis
    (its cells go into both halves, so the thinnest column near the middle). That column's interior
    cells join the Boolean's set, so no cap
    between a surface and an interior cell crosses the plane (the interior tiling welds onto
    those caps' rims), and the set is made well-composed again. Returns the axis, column (absolute
    index), plane (mm, lattice frame), the new surface and interior masks."""
    from mandible_scaffold.scaffold import tpms

    q = np.argwhere(surf)
    if not len(q):
        return None
    ax = int(np.argmax(np.ptp(q, axis=0)))
    if np.ptp(q[:, ax]) + 1 < tol.LATTICE_BOOLEAN_SPLIT_MIN_COLUMNS:
        return None
    # the column whose cells go into both halves: the thinnest of those leaving each half 35-65 %
    # of the surface cells (the median surface cell's column when none does)
    per_col = np.count_nonzero(surf | interior, axis=tuple(d for d in range(3) if d != ax))
    lower = np.cumsum(np.bincount(q[:, ax], minlength=surf.shape[ax])) / len(q)   # share in columns <= k
    ok = np.flatnonzero((lower >= 0.35) & (lower <= 0.65))
    k_rel = int(ok[np.argmin(per_col[ok])]) if len(ok) else int(np.median(q[:, ax]))
    slab = tuple(slice(k_rel, k_rel + 1) if d == ax else slice(None) for d in range(3))
    surf2 = surf.copy()
    surf2[slab] |= interior[slab]
    surf2 = tpms.well_composed(surf2)
    k = k_rel + int(offset[ax])
    c = float(origin[ax] + a * (k - 0.5 + tol.LATTICE_BOOLEAN_SPLIT_AT))
    return {"axis": ax, "column": k, "plane_mm": c, "surface": surf2, "interior": interior & ~surf2}


def _rim(F: np.ndarray, keep: np.ndarray, on: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges (u, v) of the faces ``F[keep]`` with both ends on the cut plane (``on``) whose
    reverse is no such edge: the rim the removed cut faces leave; and the row of each edge's face
    in ``F[keep]`` (a face has at most one: one with three corners on the plane is a cut face)."""
    Fk = F[keep]
    e = np.concatenate([Fk[:, [0, 1]], Fk[:, [1, 2]], Fk[:, [2, 0]]])
    face = np.tile(np.arange(len(Fk)), 3)
    both = on[e[:, 0]] & on[e[:, 1]]
    e, face = e[both], face[both]
    n = int(F.max()) + 1
    rim = ~np.isin(e[:, 1] * n + e[:, 0], e[:, 0] * n + e[:, 1])
    return e[rim], face[rim]


def _split_rim_faces(V, Fk, edges, face, points):
    """Insert ``points`` (P, 3) lying on rim edges: each face (u, v, w) of rim edge u -> v holding
    points p1..pk (ordered along it) becomes the fan (u, p1, w), (p1, p2, w), ..., (pk, v, w) (the
    same plane, the same orientation). None when a point is not inside exactly one rim edge."""
    if not len(points):
        return V, Fk
    A, B = V[edges[:, 0]], V[edges[:, 1]]
    AB = B - A
    e_of, t_of = np.empty(len(points), np.int64), np.empty(len(points))
    for s in range(0, len(points), 64):            # (64, edges) at a time
        p = points[s:s + 64]
        t = ((p[:, None, :] - A[None]) * AB[None]).sum(axis=2) / (AB * AB).sum(axis=1)[None]
        d = np.linalg.norm(A[None] + t[..., None] * AB[None] - p[:, None, :], axis=2)
        hit = (t > 0) & (t < 1) & (d < tol.LATTICE_BOOLEAN_SPLIT_WELD_MM)
        if not np.all(hit.sum(axis=1) == 1):
            return None
        e_of[s:s + 64] = hit.argmax(axis=1)
        t_of[s:s + 64] = t[np.arange(len(p)), e_of[s:s + 64]]
    new_faces, drop = [], np.zeros(len(Fk), bool)
    for e in np.unique(e_of):
        on_e = np.flatnonzero(e_of == e)
        on_e = on_e[np.argsort(t_of[on_e])]
        u, v = edges[e]
        w = next(x for x in Fk[face[e]] if x != u and x != v)
        chain = [u, *(len(V) + on_e), v]
        new_faces += [[p, q, w] for p, q in zip(chain[:-1], chain[1:])]
        drop[face[e]] = True
    return np.concatenate([V, points]), np.concatenate([Fk[~drop], np.asarray(new_faces, np.int64)])


def _join_halves(VA, FA, VB, FB, ax: int, c: float):
    """One closed mesh from the two halves' Boolean results cut by the plane x_ax = c, or None
    when the seam does not close (the caller runs the one Boolean instead).

    Both halves hold the same cut (the prosthesis' section minus the pores' there) as faces in the
    plane; they are dropped and the two rims welded. The rims agree but for two things the two
    Booleans did apart: a vertex computed a few ulps apart (B's takes A's position), and a vertex
    on a straight stretch of the rim that one Boolean kept and the other simplified away (inserted
    into the other's rim edge, whose face is split at it: :func:`_split_rim_faces`). Then every rim
    vertex is bit-identical on both sides, and the seam's edges are checked to pair
    (:func:`_seam_paired`); elsewhere both halves are closed (manifold3d)."""
    eps = tol.LATTICE_BOOLEAN_SPLIT_WELD_MM
    onA, onB = np.abs(VA[:, ax] - c) < eps, np.abs(VB[:, ax] - c) < eps
    keepA, keepB = ~onA[FA].all(axis=1), ~onB[FB].all(axis=1)
    eA, fA = _rim(FA, keepA, onA)
    eB, fB = _rim(FB, keepB, onB)
    rimA, rimB = np.unique(eA.ravel()), np.unique(eB.ravel())
    lone = rimB[match_rows(VA[rimA], VB[rimB]) < 0]
    if len(lone) and len(rimA):
        VB = VB.copy()
        for s in range(0, len(lone), 64):          # (64, rim) at a time
            lo_ = lone[s:s + 64]
            d = np.linalg.norm(VB[lo_][:, None, :] - VA[rimA][None, :, :], axis=2)
            j = d.argmin(axis=1)
            close = d[np.arange(len(lo_)), j] < eps
            VB[lo_[close]] = VA[rimA[j[close]]]
    only_b = VB[rimB][match_rows(VA[rimA], VB[rimB]) < 0]
    only_a = VA[rimA][match_rows(VB[rimB], VA[rimA]) < 0]
    ra = _split_rim_faces(VA, FA[keepA], eA, fA, only_b)
    rb = _split_rim_faces(VB, FB[keepB], eB, fB, only_a)
    if ra is None or rb is None:
        return None
    (VA, FA), (VB, FB) = ra, rb
    onA, onB = np.abs(VA[:, ax] - c) < eps, np.abs(VB[:, ax] - c) < eps
    ia, ib = np.flatnonzero(onA), np.flatnonzero(onB)
    m = match_rows(VA[ia], VB[ib])
    vmap = np.full(len(VB), -1, np.int64)
    vmap[ib[m >= 0]] = ia[m[m >= 0]]
    free = vmap < 0
    vmap[free] = len(VA) + np.arange(int(free.sum()))
    V, F = np.concatenate([VA, VB[free]]), np.concatenate([FA, vmap[FB]])
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        V, F = V[used], remap[F]
    if not _seam_paired(F, np.abs(V[:, ax] - c) < eps):
        return None
    return V, F


def _split_boolean(Lm: m3d.Manifold, cell, surf_cells: np.ndarray, split: dict, origin, what: str, name: str):
    """The surface cells' Boolean as two halves on two threads (:class:`_BooleanJob` each), joined
    (:func:`_join_halves`): ``(S_v, S_f, r_info, n_info)`` as :func:`_subtract_surface_cells`
    returns them, or None when it cannot be done (a half empty, the seam not closing)."""
    from mandible_scaffold.scaffold.tpms import tile_periodic

    ax, k, c = split["axis"], split["column"], split["plane_mm"]
    normal = tuple(1.0 if d == ax else 0.0 for d in range(3))
    p_hi, p_lo = Lm.split_by_plane(normal, c)
    # evaluated here, before the threads read them (they share the split's operands)
    if any(p.status() != m3d.Error.NoError or p.is_empty() for p in (p_lo, p_hi)):
        return None
    halves = [(p_lo, surf_cells[surf_cells[:, ax] <= k]), (p_hi, surf_cells[surf_cells[:, ax] >= k])]
    tiles = [tile_periodic(cell, cells, origin, caps=True) for _, cells in halves]
    with _BooleanJob(halves[0][0], tiles[0], f"{what}, half x{'xyz'[ax]} < {c:.4f}", name, separate=False) as lo, \
            _BooleanJob(halves[1][0], tiles[1], f"{what}, half x{'xyz'[ax]} > {c:.4f}", name, separate=False) as hi:
        import scipy.sparse.csgraph  # noqa: F401  (the shells need it: imported while the Booleans run)

        (VA, FA, rA, nA), (VB, FB, rB, nB) = lo.result(), hi.result()
    timings = {f"{k_}_{h}": v for h, job in (("lo", lo), ("hi", hi)) for k_, v in job.timings.items()}
    t0 = time.perf_counter()
    joined = _join_halves(VA, FA, VB, FB, ax, c)
    if joined is None:
        return None
    S_v, S_f = joined
    S_v, moved = separate_float32_coincident(S_v, S_f)
    timings["join"] = round(time.perf_counter() - t0, 4)
    record = {"axis": "xyz"[ax], "column": int(k), "plane_mm": c, "cells": [len(h[1]) for h in halves],
              "negative_triangles": [int(len(t.faces)) for t in tiles], "result_triangles": [rA["triangles"],
                                                                                            rB["triangles"]]}
    r_info = {"triangles": int(len(S_f)), "manifold_status": f"{rA['manifold_status']}, {rB['manifold_status']}",
              "vertices_moved_apart": moved, "split": record, "timings_s": timings}
    n_info = {"triangles": nA["triangles"] + nB["triangles"],
              "manifold_status": f"{nA['manifold_status']}, {nB['manifold_status']}",
              "volume_mm3": nA["volume_mm3"] + nB["volume_mm3"], "checks": nA["checks"], "halves": [nA, nB]}
    return S_v, S_f, r_info, n_info


def _tpms_boolean_and_interior(s: LatticeSettings, cell, prep: dict, with_negative, limits: tuple, name: str,
                               laps: _Laps) -> dict:
    """Cells, estimate and refusal, then the surface cells' one Boolean in a worker thread
    (:class:`_BooleanJob`) while this thread imports what the shells need (scipy.sparse.csgraph,
    0.1-0.35 s), then the interior tiling. Nothing big is built before the estimate is checked, and
    nothing big beside the Boolean (the interior tiling of a 1 mm period is 0.4 GB: tiled after it,
    so the Boolean phase of :func:`estimate_memory` holds as it was)."""
    from mandible_scaffold.scaffold.tpms import tile_periodic

    Pf, pm, rotated, Lv, origin = (prep[k] for k in ("Pf", "pm", "rotated", "Lv", "origin"))
    a = cell.period
    Lm = _to_manifold(Lv, Pf) if rotated else pm
    cls = classify_cells(Lv, Pf, origin, a, manifold=Lm)
    surf = _tpms_surface(cell, cls)[0]
    interior = cls["interior"] & ~surf
    split = _split_plan(surf, interior, cls["offset"], origin, a) if s.tpms.boolean_split else None
    if split is not None:
        surf, interior = split["surface"], split["interior"]
    surf, surf_cells, core, boolean = _tpms_surface(cell, {"surface": surf, "offset": cls["offset"]})
    if split is not None:           # the column in both halves
        slab = surf_cells[:, split["axis"]] == split["column"]
        boolean += int(np.count_nonzero(slab)) * core
    int_cells = np.argwhere(interior) + cls["offset"]
    est = _tpms_estimate(core, boolean, len(surf_cells), len(int_cells), len(Pf))
    laps.lap("classify_cells")
    mem = estimate_memory(est, None, with_negative=with_negative is True)
    _tpms_limits(s, cell, est, mem, *limits)
    what = "TPMS lattice negative (surface cells)"
    result = None if split is None else _split_boolean(Lm, cell, surf_cells, split, origin, what, name)
    laps.lap("boolean_split")
    if result is None:           # one Boolean (no split asked or possible, or the seam did not close)
        til_s = tile_periodic(cell, surf_cells, origin, caps=True)
        laps.lap("tile_surface")
        with _BooleanJob(Lm, til_s, what, name) as job:
            import scipy.sparse.csgraph  # noqa: F401  (the shells need it: imported while the Boolean runs)

            result = job.result()
        laps.timings.update({f"{k}_worker": v for k, v in job.timings.items()})
        result[2]["split"] = None if split is None else "tried: the seam did not close; one Boolean"
        del til_s
    laps.lap("boolean")
    til_i = tile_periodic(cell, int_cells, origin, caps=False) if len(int_cells) else None
    laps.lap("tile_interior")
    return {"boolean": result, "surface": surf, "interior": interior, "surface_cells": surf_cells,
            "interior_cells": int_cells, "cls": cls, "estimate": est, "memory": mem, "Lm": Lm, "til_i": til_i,
            "triangles_boolean_negative": int(result[3]["triangles"])}


def _cell_cache_warnings(record: dict) -> list:
    """A cache entry that could not be used (it was recomputed, never trusted): the warning."""
    if record.get("status") != "recomputed":
        return []
    from mandible_scaffold.checks import warning

    return [warning("tpms_cell_cache_unreadable",
                    f"the cached TPMS unit cell {record.get('path')} could not be used ({record.get('reason')}); it "
                    f"was recomputed and the entry rewritten. Nothing to do unless it recurs: then check the disk, "
                    f"or set MANDIBLE_SCAFFOLD_CELL_CACHE to another directory (or off)")]


def make_tpms_scaffold(prosthesis, settings: SettingsLike, *, with_negative: Union[bool, str] = True,
                       name: str = "prosthesis", check_result: bool = True, memory_limit_gb: Optional[float] = None,
                       memory_limit_source: str = "memory_limit_gb", as_arrays: bool = False):
    """Scaffold = prosthesis − TPMS pore phase, as :func:`make_scaffold` builds the Cartesian one.

    The unit cell (:mod:`mandible_scaffold.scaffold.tpms`) is meshed once to the chord tolerance,
    the isovalue solved for the target porosity; surface cells (made well-composed) are tiled, closed
    by their wall caps, validated and subtracted in one manifold3d Boolean; interior cells are tiled
    straight into the result, inside out, and welded on along the caps of the walls between the two.
    Returns ``(scaffold, negative, report)`` like :func:`make_scaffold`.
    """
    s = parse_lattice(settings)
    if s.tpms.grading is not None:
        return make_graded_tpms_scaffold(prosthesis, s, with_negative=with_negative, name=name,
                                         check_result=check_result, memory_limit_gb=memory_limit_gb,
                                         memory_limit_source=memory_limit_source, as_arrays=as_arrays)
    laps = _Laps()
    # the prosthesis is checked by edge pairing, signed volume, finiteness and manifold3d status():
    # together trimesh's is_volume (watertight, winding consistent, finite, volume > 0), so its second
    # implementation is not run (nor trimesh imported) here
    prep = _prepare(prosthesis, s, name, laps, use_trimesh=False)
    Pf, pm, R, rotated, Lv, origin = (prep[k] for k in ("Pf", "pm", "R", "rotated", "Lv", "origin"))
    cell, solve = _tpms_cell(s)
    laps.lap("unit_cell")
    a = cell.period
    plan = _tpms_boolean_and_interior(s, cell, prep, with_negative, _memory_limit(s, memory_limit_gb,
                                                                                  memory_limit_source), name, laps)
    S_v, S_f, r_info, n_info = plan["boolean"]
    surf, interior, surf_cells, int_cells, cls, est, mem = (plan[k] for k in (
        "surface", "interior", "surface_cells", "interior_cells", "cls", "estimate", "memory"))
    verts, faces, method, r_info = _tpms_assemble(S_v, S_f, r_info, plan["Lm"], cell, surf_cells, int_cells,
                                                  plan["til_i"], surf, interior, cls["offset"], origin, name, laps)
    face_shell, shell_vol = _mesh_shells(verts, faces)
    p_solids, p_cavities = _prosthesis_shells(pm)
    verts, faces, sh = _drop_shells(verts, faces, face_shell, shell_vol, p_solids)
    if rotated:
        verts = verts @ R.T
    laps.lap("shells")
    scaffold, s_info = _final_solid(verts, faces, name, check_result, laps, as_arrays, volume=sh["volume_kept_mm3"])
    allc = np.concatenate([surf_cells, int_cells]) if len(int_cells) else surf_cells
    negative = None
    if with_negative:
        negative = NegativeCells(settings=s, cells=np.ascontiguousarray(allc, np.int64), origin=origin,
                                 frame_axes=np.asarray(R, float))
        if with_negative is True:
            negative = negative.mesh()
            laps.lap("negative")
    common, warnings = _common_report(s, prep, name, prep["p_info"], s_info, sh, p_solids, p_cavities, laps,
                                      f"{s.kind} pores (period {a} mm)")
    warnings += _cell_cache_warnings(solve.get("cache") or {})
    report = {
        "method": method, "settings": s.design_dump(), "frame_axes": R.T.round(12).tolist(),
        "origin_lattice_mm": origin.tolist(),
        "unit_cell": {"kind": cell.kind, "form": cell.form, "period_mm": a, "isovalue": cell.isovalue,
                      "isovalue_solve": {k: v for k, v in solve.items()}, "divisions_per_period": cell.divisions,
                      "chord_error_mm": cell.chord_error_mm, "chord_tolerance_mm": cell.chord_tolerance_mm,
                      "triangles": int(len(cell.faces)), "triangles_core": est["core_triangles"],
                      "triangles_level_set": cell.triangles_grid, "decimation": cell.decimation,
                      "pore_volume_mm3": cell.volume, "pore_fraction": cell.porosity},
        "cells": {"surface": int(len(surf_cells)), "interior": int(len(int_cells)),
                  "surface_added_well_composed": int(np.count_nonzero(surf & ~cls["surface"])),
                  "bounding_box": int(np.prod(cls["shape"] - 2))},
        "estimate": est, "memory_estimate": mem,
        "triangles": {"prosthesis": int(len(Pf)), "boolean_negative": plan["triangles_boolean_negative"],
                      "negative": None if negative is None or isinstance(negative, NegativeCells) else int(len(negative.faces)),
                      "scaffold": int(len(faces))},
        **common, "volume_negative_mm3": len(allc) * cell.volume,
        "checks": {"prosthesis": prep["p_info"], "negative": n_info, "boolean_result": r_info, "scaffold": s_info},
        "warnings": warnings, "timings_s": laps.timings, "total_s": round(time.perf_counter() - laps.start, 4)}
    return scaffold, negative, report


def porosity_map(scaffold: m3d.Manifold, prosthesis: m3d.Manifold, field, edges_mm) -> list[dict]:
    """Porosity of the part in bands of distance d from the cut faces, exactly from mesh volumes.

    The part with d >= delta is the intersection of half-spaces (each plane oriented into the part),
    so ``trim_by_plane`` cuts it exactly; a band's porosity is 1 - (scaffold volume in the band) /
    (prosthesis volume in the band). ``edges_mm`` ascending; the last band is open-ended."""
    def beyond(man, delta):
        for n, o in zip(field.normals, field.offsets):
            man = man.trim_by_plane(tuple(float(v) for v in n), float(o + delta))
        return float(man.volume())

    vs = [beyond(scaffold, d) for d in edges_mm] + [0.0]
    vp = [beyond(prosthesis, d) for d in edges_mm] + [0.0]
    out = []
    for i, d0 in enumerate(edges_mm):
        d1 = edges_mm[i + 1] if i + 1 < len(edges_mm) else None
        band_p, band_s = vp[i] - vp[i + 1], vs[i] - vs[i + 1]
        mid = d0 if d1 is None else 0.5 * (d0 + d1)
        out.append({"distance_mm": [float(d0), None if d1 is None else float(d1)],
                    "porosity_design": float(field.porosity(mid)),
                    "porosity_mesh": float(1.0 - band_s / band_p) if band_p > 0 else None,
                    "prosthesis_volume_mm3": band_p})
    return out


def make_graded_tpms_scaffold(prosthesis, settings: SettingsLike, *,
                              with_negative: Union[bool, str] = True, name: str = "prosthesis",
                              check_result: bool = True, memory_limit_gb: Optional[float] = None,
                              memory_limit_source: str = "memory_limit_gb", as_arrays: bool = False):
    """A TPMS scaffold whose porosity is graded with the distance from the cut faces
    (``lattice.tpms.grading``, :class:`mandible_scaffold.scaffold.tpms.GradedField`).

    The cells are no longer copies of one cell, so the pore phase over the part's box is one
    manifold3d level set of the graded field (at the grid the unit cells of its porosity range
    need for the chord tolerance, its chord error measured), validated and subtracted in one
    Boolean. Returns ``(scaffold, None, report)``; the report's ``porosity_map`` gives design and
    mesh porosity in bands of distance from the cut faces (:func:`porosity_map`)."""
    from mandible_scaffold.scaffold import tpms

    s = parse_lattice(settings)
    laps = _Laps()
    prep = _prepare(prosthesis, s, name, laps, use_trimesh=False)    # as make_tpms_scaffold's
    Pf, pm, R, rotated, Lv, origin = (prep[k] for k in ("Pf", "pm", "R", "rotated", "Lv", "origin"))
    field = tpms.graded_field(s, origin, R, prep["Pv"].mean(axis=0))
    laps.lap("unit_cell")
    lo, hi = Lv.min(axis=0), Lv.max(axis=0)
    steps = np.ceil((hi - lo) / (field.period / field.divisions)) + 5
    est_tri = int(np.prod(steps) * 2 * tol.TPMS_GRADED_TRIANGLES_PER_POINT)
    est = {"grid_points": int(np.prod(steps) * 2), "negative_triangles": est_tri,
           "boolean_negative_triangles": est_tri, "scaffold_triangles": est_tri + len(Pf),
           "scaffold_triangles_expected": int(0.6 * est_tri) + len(Pf)}
    mem = estimate_memory(est, None, with_negative=False)
    limit, source = _memory_limit(s, memory_limit_gb, memory_limit_source)
    if est_tri > s.max_triangles or (limit is not None and mem["peak_mb"] > 1000.0 * limit):
        raise ConfigError(f"graded lattice {s.kind}, period {field.period} mm: about {est_tri:,} triangles and "
                          f"{mem['peak_mb'] / 1000:.1f} GB (limits: lattice.max_triangles {s.max_triangles:,}, "
                          f"{limit} GB from {source}); use a larger period_mm or chord_tolerance_mm")
    Lm = _to_manifold(Lv, Pf) if rotated else pm
    nm, mesh_info = tpms.graded_pore_mesh(field, lo, hi)
    laps.lap("level_set")
    Nv, _ = _from_manifold(nm)
    n_info = check_manifold(nm, Nv, "graded TPMS pore phase")
    del Nv
    laps.lap("check_negative")
    S_v, S_f, r_info = _subtract(Lm, nm, name)
    laps.lap("boolean")
    face_shell, shell_vol = _mesh_shells(S_v, S_f)
    p_solids, p_cavities = _prosthesis_shells(pm)
    verts, faces, sh = _drop_shells(S_v, S_f, face_shell, shell_vol, p_solids)
    scaf_lattice = _to_manifold(verts, faces)
    edges = list(np.linspace(0.0, field.ramp_mm, tol.TPMS_MAP_BINS))
    pmap = porosity_map(scaf_lattice, Lm, field, edges)
    laps.lap("porosity_map")
    if rotated:
        verts = verts @ R.T
    laps.lap("shells")
    scaffold, s_info = _final_solid(verts, faces, name, check_result, laps, as_arrays, volume=sh["volume_kept_mm3"])
    common, warnings = _common_report(s, prep, name, prep["p_info"], s_info, sh, p_solids, p_cavities, laps,
                                      f"graded {s.kind} pores (period {field.period} mm)")
    if mesh_info["chord_error_mm"] > mesh_info["chord_tolerance_mm"]:
        from mandible_scaffold.checks import warning

        warnings.append(warning("tpms_chord_error_above_tolerance",
                                f"graded level set: chord error {mesh_info['chord_error_mm']:.3g} mm is above "
                                f"lattice.tpms.chord_tolerance_mm {mesh_info['chord_tolerance_mm']:.3g} (the unit "
                                f"cells met it); the walls deviate that far from the implicit surface: lower "
                                f"chord_tolerance_mm if that matters for the print"))
    report = {
        "method": "graded TPMS: one level set of the graded field over the part's box + one Boolean",
        "settings": s.design_dump(), "frame_axes": R.T.round(12).tolist(), "origin_lattice_mm": origin.tolist(),
        "unit_cell": {"kind": s.kind, "form": s.tpms.form, "period_mm": field.period,
                      "porosity_isovalue_relation": [list(x) for x in field.relation], **mesh_info,
                      "pore_fraction": None},
        "grading": {"field": "distance d from the nearest cut face (resection plane), mm",
                    "porosity": "p(d) = porosity_near + (porosity_far - porosity_near) * smoothstep(d / ramp_mm)",
                    "porosity_near": field.porosity_near, "porosity_far": field.porosity_far,
                    "ramp_mm": field.ramp_mm},
        "porosity_map": pmap, "cells": None, "estimate": est, "memory_estimate": mem,
        "triangles": {"prosthesis": int(len(Pf)), "boolean_negative": int(nm.num_tri()), "negative": None,
                      "scaffold": int(len(faces))},
        **common, "volume_negative_mm3": float(nm.volume()),
        "checks": {"prosthesis": prep["p_info"], "negative": n_info, "boolean_result": r_info, "scaffold": s_info},
        "warnings": warnings, "timings_s": laps.timings, "total_s": round(time.perf_counter() - laps.start, 4)}
    return scaffold, None, report
