"""Triply periodic minimal surface (TPMS) unit cells: gyroid, Schwarz P, diamond; sheet or skeletal.

The implicit functions (k = 2 pi / a, a the period in mm, coordinates in the lattice frame, mm):

- gyroid:    g = sin kx cos ky + sin ky cos kz + sin kz cos kx            (|g| <= 1.5)
- schwarz_p: g = cos kx + cos ky + cos kz                                (|g| <= 3)
- diamond:   g = sin kx sin ky sin kz + sin kx cos ky cos kz
                 + cos kx sin ky cos kz + cos kx cos ky sin kz           (|g| <= sqrt 2)

Material: *sheet* ``|g| < c`` (a wall of thickness ~ 2c / |grad g| around the minimal surface, the
pore space two interwoven labyrinths); *skeletal* ``g > c`` (one labyrinth is bone, the other pore).
The pore phase (the lattice *negative*, as for the Cartesian channels) is the rest.

Unit cell, meshed once (no voxels of the part)
----------------------------------------------
The pore phase of one cell [-a/2, a/2]^3 is meshed by manifold3d's level set (marching tetrahedra
on a body-centred cubic grid, vertices placed on the surface to a tolerance) over the cell grown by
two grid steps, then intersected with the exact cube. The grid is periodic with the function, so
the cross-sections on opposite walls are the same polygon (measured: 1e-15 mm apart); they are
snapped to be bit-identical (:func:`_periodic_map`), which is what lets :func:`tile_periodic` weld
copies of the cell topologically. The grid is refined (``tol.TPMS_CELL_DIVISIONS``) until the chord
error, the largest first-order distance ``|g - c| / |grad g|`` of ten points per triangle (corners'
centroid, edge midpoints, seven fixed barycentric points), is within the requested tolerance.

Porosity as the user's number
-----------------------------
For a target porosity the isovalue is solved: the first guess is a quantile of g over a midpoint
grid of ``tol.TPMS_QUADRATURE_SAMPLES``^3 points of the cell (porosity = share of the cell in the
pore phase); then secant steps on the exact volume of the meshed cell (manifold3d's volume of the
closed cell solid) until it is within ``tol.TPMS_POROSITY_SOLVE_TOL`` of the target.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Optional

import manifold3d as m3d
import numpy as np

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import ConfigError, QAError

KINDS = ("gyroid", "schwarz_p", "diamond")
#: Largest |g| of each kind (the isovalue's range).
G_MAX = {"gyroid": 1.5, "schwarz_p": 3.0, "diamond": math.sqrt(2.0)}


def implicit(kind: str, points: np.ndarray, period: float) -> np.ndarray:
    """g at ``points`` ((m, 3) mm, lattice frame) for a period ``period`` mm: (m,) values."""
    k = 2.0 * np.pi / period
    x, y, z = (k * np.asarray(points, float)[:, i] for i in range(3))
    if kind == "gyroid":
        return np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z) + np.sin(z) * np.cos(x)
    if kind == "schwarz_p":
        return np.cos(x) + np.cos(y) + np.cos(z)
    if kind == "diamond":
        sx, sy, sz, cx, cy, cz = np.sin(x), np.sin(y), np.sin(z), np.cos(x), np.cos(y), np.cos(z)
        return sx * sy * sz + sx * cy * cz + cx * sy * cz + cx * cy * sz
    raise ConfigError(f"lattice.kind {kind!r}: TPMS kinds are {', '.join(KINDS)}")


def gradient(kind: str, points: np.ndarray, period: float) -> np.ndarray:
    """grad g at ``points`` ((m, 3) mm): (m, 3), per mm."""
    k = 2.0 * np.pi / period
    x, y, z = (k * np.asarray(points, float)[:, i] for i in range(3))
    sx, sy, sz, cx, cy, cz = np.sin(x), np.sin(y), np.sin(z), np.cos(x), np.cos(y), np.cos(z)
    if kind == "gyroid":
        g = [cx * cy - sz * sx, -sx * sy + cy * cz, -sy * sz + cz * cx]
    elif kind == "schwarz_p":
        g = [-sx, -sy, -sz]
    elif kind == "diamond":
        g = [cx * sy * sz + cx * cy * cz - sx * sy * cz - sx * cy * sz,
             sx * cy * sz - sx * sy * cz + cx * cy * cz - cx * sy * sz,
             sx * sy * cz - sx * cy * sz - cx * sy * sz + cx * cy * cz]
    else:
        raise ConfigError(f"lattice.kind {kind!r}: TPMS kinds are {', '.join(KINDS)}")
    return k * np.stack(g, axis=1)


def pore_field(kind: str, form: str, g: np.ndarray, c: float) -> np.ndarray:
    """Positive in the pore phase: sheet ``|g| - c``, skeletal ``c - g`` (material g > c)."""
    return np.abs(g) - c if form == "sheet" else c - g


def _scalar_pore_sdf(kind: str, form: str, c: float, period: float, divisions: int = 1):
    """The pore field as the scalar callable manifold3d's level set calls once per grid point.

    Coordinates are first wrapped into one period on a grid of period / (4096 divisions) (0.07 um
    at 3 mm, 11 divisions), so points a period apart give the very same float: where g is at the
    isovalue to rounding (c = 0 at the cell corners of a 50 % skeletal gyroid) both walls still
    see the same sign, and the cell's opposite walls come out equal."""
    m = 4096 * int(divisions)
    q = period / m
    sin, cos = math.sin, math.cos
    k = 2.0 * math.pi / m          # on the wrapped integer coordinate

    def wrap(x):
        return int(round(x / q)) % m
    if kind == "gyroid":
        def g(x, y, z):
            x, y, z = k * wrap(x), k * wrap(y), k * wrap(z)
            return sin(x) * cos(y) + sin(y) * cos(z) + sin(z) * cos(x)
    elif kind == "schwarz_p":
        def g(x, y, z):
            return cos(k * wrap(x)) + cos(k * wrap(y)) + cos(k * wrap(z))
    else:
        def g(x, y, z):
            x, y, z = k * wrap(x), k * wrap(y), k * wrap(z)
            sx, sy, sz, cx, cy, cz = sin(x), sin(y), sin(z), cos(x), cos(y), cos(z)
            return sx * sy * sz + sx * cy * cz + cx * sy * cz + cx * cy * sz
    if form == "sheet":
        return lambda x, y, z: abs(g(x, y, z)) - c
    return lambda x, y, z: c - g(x, y, z)


def isovalue_range(kind: str, form: str) -> tuple[float, float]:
    """Isovalues c that leave both phases: sheet (0, max|g|), skeletal (-max|g|, max|g|)."""
    gm = G_MAX[kind]
    return (0.0, gm) if form == "sheet" else (-gm, gm)


def quadrature_porosity(kind: str, form: str, c: float, samples: int = tol.TPMS_QUADRATURE_SAMPLES) -> float:
    """Share of the cell in the pore phase at isovalue c, by the midpoint rule on samples^3 points."""
    g = _quadrature_g(kind, samples)
    return float(np.mean(pore_field(kind, form, g, c) > 0))


@functools.lru_cache(maxsize=8)
def _quadrature_g(kind: str, samples: int) -> np.ndarray:
    u = (np.arange(samples) + 0.5) / samples - 0.5          # unit period: porosity does not depend on a
    P = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    return implicit(kind, P, 1.0)


def quadrature_isovalue(kind: str, form: str, porosity: float) -> float:
    """First guess of c for a porosity (fraction): a quantile of g on the quadrature grid."""
    g = _quadrature_g(kind, tol.TPMS_QUADRATURE_SAMPLES)
    if form == "sheet":                                      # pore: |g| > c
        return float(np.quantile(np.abs(g), 1.0 - porosity))
    return float(np.quantile(g, porosity))                  # pore: g < c


@dataclass(frozen=True)
class TpmsCell:
    """The pore phase of one cell [-a/2, a/2]^3, closed, with its wall faces marked.

    ``verts`` (V, 3) cell-local mm, wall coordinates exactly +-a/2 and opposite walls' vertices
    bit-identical after a shift by a; ``faces`` (F, 3) outward (out of the pore solid);
    ``wall_of_face`` (F,) wall 2*axis + side (side 0: -a/2, 1: +a/2) of a face lying in a wall
    (a *cap*), -1 for the TPMS surface itself; ``canon`` (V,) and ``shift`` (V, 3): vertex v is
    vertex ``canon[v]`` of the cell ``shift[v]`` steps up (shift 1 on the axes where v lies on the
    + wall), the key that welds neighbouring copies.
    """

    kind: str
    form: str
    period: float
    isovalue: float
    divisions: int
    verts: np.ndarray
    faces: np.ndarray
    wall_of_face: np.ndarray
    canon: np.ndarray
    shift: np.ndarray
    volume: float              # pore volume of the cell, mm^3
    chord_error_mm: float
    chord_tolerance_mm: float
    triangles_grid: int = 0    # the level set's cell before decimation
    decimation: Optional[dict] = None   # decimate_cell's record, None when not decimated

    @property
    def porosity(self) -> float:
        return self.volume / self.period ** 3

    @property
    def core_faces(self) -> np.ndarray:
        return self.faces[self.wall_of_face < 0]


def _mesh_pore_cell(kind: str, form: str, c: float, period: float, divisions: int):
    """(vertices, faces, volume) of the pore phase in the cell, by level set and one cube intersection."""
    a = float(period)
    h = a / divisions
    pad = 2.0 * h                   # two grid steps: the grid is periodic inside, not at its bounds
    sdf = _scalar_pore_sdf(kind, form, c, a, divisions)
    # a hair under h, so the grid has exactly divisions + 4 steps (manifold3d floors extent / edge)
    ls = m3d.Manifold.level_set(sdf, [-a / 2 - pad] * 3 + [a / 2 + pad] * 3, h * (1.0 - 1e-9), 0.0, 1e-3 * h)
    if ls.status() != m3d.Error.NoError or ls.is_empty():
        raise QAError(f"TPMS {kind} {form} cell (period {a} mm, isovalue {c:.6g}): level set failed "
                      f"({ls.status().name}, {ls.num_tri()} triangles)")
    cell = ls ^ m3d.Manifold.cube([a, a, a], True)
    if cell.status() != m3d.Error.NoError or cell.is_empty():
        raise QAError(f"TPMS {kind} {form} cell (period {a} mm, isovalue {c:.6g}): the pore phase is empty or "
                      f"invalid ({cell.status().name}); the isovalue leaves no pore space")
    mesh = cell.to_mesh64()
    V = np.array(np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3], order="C")
    F = np.asarray(mesh.tri_verts).astype(np.int64).reshape(-1, 3)
    return V, F, float(cell.volume())


def _periodic_map(V: np.ndarray, F: np.ndarray, a: float, what: str):
    """Snap walls, find each + wall vertex's counterpart on the - walls; returns
    (V snapped, wall_of_face, canon, shift). Raises QAError when the walls are not periodic."""
    eps = tol.TPMS_PERIODIC_MATCH_REL * a * 1e3       # snapping: manifold's cut points, 1e-15 off
    V = V.copy()
    plus = np.zeros(V.shape, bool)
    minus = np.zeros(V.shape, bool)
    for ax in range(3):
        plus[:, ax] = np.abs(V[:, ax] - a / 2) < eps
        minus[:, ax] = np.abs(V[:, ax] + a / 2) < eps
        V[plus[:, ax], ax] = a / 2
        V[minus[:, ax], ax] = -a / 2
    shift = plus.astype(np.int64)
    canon = np.arange(len(V))
    moved = np.nonzero(plus.any(axis=1))[0]
    base = np.nonzero(~plus.any(axis=1))[0]
    if len(moved):
        from scipy.spatial import cKDTree     # only when a cell is meshed (a cached cell needs no scipy.spatial)

        target = V[moved] - a * shift[moved]
        d, j = cKDTree(V[base]).query(target)
        cand = base[j]
        ok = (d < tol.TPMS_PERIODIC_MATCH_REL * a) & np.all(minus[cand] | ~plus[moved], axis=1)
        ok &= np.all(minus[cand] == (minus[moved] | plus[moved]), axis=1)
        if not ok.all():
            bad = moved[~ok][0]
            raise QAError(f"{what}: the cell's walls are not periodic (vertex at {V[bad].round(6).tolist()} mm has "
                          f"no counterpart a period away, nearest {d[~ok].max():.3g} mm); try another chord tolerance")
        canon[moved] = cand
        V[moved] = V[cand] + a * shift[moved]
    wall_of_face = np.full(len(F), -1, np.int64)
    for ax in range(3):
        for side, flag in enumerate((minus, plus)):
            on = flag[F, ax].all(axis=1)
            wall_of_face[on] = 2 * ax + side
    # every canonical vertex is its own canon (a - wall vertex is never shifted)
    assert np.all(canon[canon] == canon)
    return V, wall_of_face, canon, shift


#: The ten fixed barycentric points of a triangle at which the chord error is taken: the centroid,
#: the edge midpoints and seven more (rows sum to one).
_CHORD_W = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [2, 1, 0],
                     [0, 2, 1], [1, 0, 2]], float)
_CHORD_W /= _CHORD_W.sum(axis=1, keepdims=True)


def triangle_chord_errors(kind: str, form: str, c: float, period: float, T: np.ndarray) -> np.ndarray:
    """(m,) the largest first-order distance ``|field| / |grad g|`` (mm) of the ten fixed points of each
    triangle of ``T`` ((m, 3, 3) mm) from the surface g = c (sheet: |g| = c)."""
    if len(T) == 0:
        return np.zeros(0)
    P = np.einsum("sj,fjk->fsk", _CHORD_W, T).reshape(-1, 3)
    dist = np.abs(pore_field(kind, form, implicit(kind, P, period), c))
    grad = np.linalg.norm(gradient(kind, P, period), axis=1)
    return (dist / np.maximum(grad, 1e-12)).reshape(len(T), -1).max(axis=1)


def chord_error(kind: str, form: str, c: float, period: float, verts: np.ndarray, faces: np.ndarray) -> float:
    """Largest first-order distance (mm) of ten sample points per triangle from the surface g = c
    (sheet: |g| = c): ``|field| / |grad g|`` at the centroid, the edge midpoints and seven fixed
    barycentric points."""
    e = triangle_chord_errors(kind, form, c, period, verts[faces])
    return float(e.max()) if len(e) else 0.0


# --------------------------------------------------------------------------- decimated unit cell
#
# The level set's marching tetrahedra place triangles on a uniform grid, so the flat parts of the
# surface carry as many triangles as the curved ones: far more than the chord tolerance needs. The
# cell is thinned by half-edge collapses (vertex v merged into a neighbour u), each kept only when
# every triangle it changes still meets the chord tolerance by the same ten-point measure, faces the
# way the surface does and the mesh stays a closed 2-manifold. Vertices never move, so every one is
# still a level-set vertex on the surface (to 1e-3 grid step), and the isovalue is solved again on
# the decimated cell's exact volume. The walls stay periodic: a vertex on one wall may only slide
# along the cut curve to its neighbour there, and its twin a period across does the same in the same
# round, so opposite walls keep bit-identical polygons; vertices on cube edges and corners stay.


def _outward(kind: str, form: str, period: float, P: np.ndarray) -> np.ndarray:
    """(m, 3) unit outward normal of the pore solid (-grad of the pore field) at ``P`` (m, 3)."""
    gr = gradient(kind, P, period)
    gr = -gr * np.sign(implicit(kind, P, period))[:, None] if form == "sheet" else gr
    return gr / np.maximum(np.linalg.norm(gr, axis=1, keepdims=True), 1e-300)


def _wall_flags(V: np.ndarray, a: float) -> np.ndarray:
    """(n, 6) bool: vertex on wall 2 * axis + side (coordinates are exactly +-a/2 after snapping)."""
    return np.stack([V[:, w // 2] == (a / 2 if w % 2 else -a / 2) for w in range(6)], axis=1)


def _twins(V: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """(3, n): the vertex a period across axis ax of each vertex on an ax wall, else -1."""
    tw = np.full((3, len(V)), -1, np.int64)
    for ax in range(3):
        on = np.nonzero(flags[:, 2 * ax] | flags[:, 2 * ax + 1])[0]
        index = {V[i].tobytes(): int(i) for i in on}
        for i in on:
            p = V[i].copy()
            p[ax] = -p[ax]                                   # -a/2 <-> +a/2 exactly
            tw[ax, i] = index.get(p.tobytes(), -1)
    return tw


class _ChordCache:
    """Chord errors of surface triangles by their (sorted) vertex ids, so a round tests only new
    triangles; inf for a triangle whose normal turns more than TPMS_DECIMATE_MAX_TURN_DEG from the
    implicit surface's at its centroid, or that lies in a wall plane (it would be taken for a cap)."""

    def __init__(self, kind: str, form: str, c: float, period: float, V: np.ndarray, flags: np.ndarray):
        self.args, self.V, self.n, self.flags = (kind, form, c, period), V, len(V), flags
        self.keys, self.vals = np.zeros(0, np.int64), np.zeros(0)
        self.cos_max = math.cos(math.radians(tol.TPMS_DECIMATE_MAX_TURN_DEG))

    def _measure(self, F: np.ndarray) -> np.ndarray:
        kind, form, c, a = self.args
        T = self.V[F]
        e = triangle_chord_errors(kind, form, c, a, T)
        nn = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
        ok = np.einsum("ij,ij->i", nn, _outward(kind, form, a, T.mean(axis=1))) > self.cos_max * np.linalg.norm(nn, axis=1)
        fl = self.flags[F]
        ok &= ~(fl[:, 0] & fl[:, 1] & fl[:, 2]).any(axis=1)
        return np.where(ok, e, np.inf)

    def __call__(self, F: np.ndarray) -> np.ndarray:
        s = np.sort(F, axis=1)
        k = (s[:, 0] * self.n + s[:, 1]) * self.n + s[:, 2]
        pos = np.minimum(np.searchsorted(self.keys, k), max(len(self.keys) - 1, 0))
        hit = self.keys[pos] == k if len(self.keys) else np.zeros(len(k), bool)
        out = np.empty(len(k))
        out[hit] = self.vals[pos[hit]]
        if not hit.all():
            uk, first, inv = np.unique(k[~hit], return_index=True, return_inverse=True)
            e = self._measure(F[~hit][first])
            out[~hit] = e[inv]
            keys, vals = np.concatenate([self.keys, uk]), np.concatenate([self.vals, e])
            order = np.argsort(keys, kind="stable")
            self.keys, self.vals = keys[order], vals[order]
        return out


def _edge_keys(x: np.ndarray, y: np.ndarray, n: int) -> np.ndarray:
    return np.minimum(x, y) * n + np.maximum(x, y)


def _new_triangles_ok(a, V, Fo, Fn, is_cap, flags, vv, uu, cap_keys, chord) -> tuple:
    """For each changed face (old ``Fo``, new ``Fn``, rows of candidate collapses vv -> uu, ``chord``
    the new surface faces' cached errors): is it still valid, and its chord error. Valid: not
    degenerate, not turned over against the old face by more than TPMS_DECIMATE_MAX_TURN_DEG (the
    surface's normal and the wall planes are :class:`_ChordCache`'s), no new surface edge in a
    wall unless it was a cap edge (the cut curve moves along, never across, a wall)."""
    n = len(V)
    To, Tn = V[Fo], V[Fn]
    no = np.cross(To[:, 1] - To[:, 0], To[:, 2] - To[:, 0])
    nn = np.cross(Tn[:, 1] - Tn[:, 0], Tn[:, 2] - Tn[:, 0])
    ln, lo = np.linalg.norm(nn, axis=1), np.linalg.norm(no, axis=1)
    cos_max = math.cos(math.radians(tol.TPMS_DECIMATE_MAX_TURN_DEG))
    good = (ln > 1e-12 * a * a) & (np.einsum("ij,ij->i", no, nn) > cos_max * ln * lo)
    err = np.zeros(len(Fn))
    core = np.nonzero(~is_cap)[0]
    if len(core):
        Fc, uc, vc = Fn[core], uu[core], vv[core]
        err[core] = chord
        ok = np.isfinite(chord)
        for j in range(3):                                  # edges (u, y) new in the face
            y = Fc[:, j]
            in_wall = (flags[uc] & flags[y]).any(axis=1) & (y != uc)
            ok &= ~(in_wall & ~np.isin(_edge_keys(vc, y, n), cap_keys))
        good[core] &= ok
    return good, err


def _collapse_candidates(cell_args, V, F, is_cap, flags, tol_mm, chord_of, active):
    """Valid half-edge collapses v -> u of the closed cell mesh: (v, u, edge length, adjacency).

    A vertex off the walls may go to any neighbour, one on a single wall only along a cut-curve edge
    (core and cap both hold it) to a neighbour on that wall; vertices on two or three walls stay.
    The link condition (exactly two common neighbours) keeps the mesh a 2-manifold. Only vertices
    in ``active`` (n,) are tried."""
    from scipy.sparse import coo_matrix

    n, m = len(V), len(F)
    nw = flags.sum(axis=1)
    v, u = F.ravel(), F[:, [1, 2, 0]].ravel()                 # every directed edge once (closed mesh)
    k = _edge_keys(v, u, n)
    cap_keys = np.unique(_edge_keys(F[is_cap].ravel(), F[is_cap][:, [1, 2, 0]].ravel(), n))
    core_keys = np.unique(_edge_keys(F[~is_cap].ravel(), F[~is_cap][:, [1, 2, 0]].ravel(), n))
    on_curve = np.isin(k, cap_keys) & np.isin(k, core_keys)
    ok = active[v] & ((nw[v] == 0) | ((nw[v] == 1) & on_curve & (flags[v] & flags[u]).any(axis=1)))
    A = coo_matrix((np.ones(3 * m, np.int32), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.int32)
    v, u = v[ok], u[ok]
    common = np.asarray((A @ A)[v, u]).ravel()
    v, u = v[common == 2], u[common == 2]
    # the star of each v (vertex -> faces), minus the two faces holding u, with v replaced by u
    order = np.argsort(F.ravel(), kind="stable")
    ptr = np.concatenate([[0], np.cumsum(np.bincount(F.ravel(), minlength=n))])
    deg = ptr[v + 1] - ptr[v]
    row = np.repeat(np.arange(len(v)), deg)
    f = order[np.arange(int(deg.sum())) - np.repeat(np.cumsum(deg) - deg, deg) + np.repeat(ptr[v], deg)] // 3
    Fo = F[f]
    keep = ~(Fo == u[row][:, None]).any(axis=1)
    row, f, Fo = row[keep], f[keep], Fo[keep]
    Fn = np.where(Fo == v[row][:, None], u[row][:, None], Fo)
    chord = chord_of(Fn[~is_cap[f]])
    good, err = _new_triangles_ok(cell_args[3], V, Fo, Fn, is_cap[f], flags, v[row], u[row], cap_keys, chord)
    bad = np.zeros(len(v), bool)
    np.logical_or.at(bad, row, ~good | (err > tol_mm))
    return v[~bad], u[~bad], np.linalg.norm(V[v[~bad]] - V[u[~bad]], axis=1), A


def _select_collapses(v, u, cost, A, flags, twins) -> tuple[list, list]:
    """Collapses of one round, shortest edge first, with disjoint closed 1-rings (so each was tested
    on the mesh it is applied to); a wall vertex's collapse only together with its twin's.

    Whether a collapse of v can be taken depends on u only through its twin's validity, so each v
    is represented by its cheapest candidate whose twin (if any) is valid: the greedy pass then
    visits each vertex once."""
    n = A.shape[0]
    nw = flags.sum(axis=1)
    ax = np.argmax(flags[v], axis=1) // 2
    tv = np.where(nw[v] == 1, twins[ax, v], -1)
    tu = np.where(nw[v] == 1, twins[ax, u], -1)
    wall = nw[v] == 1
    ok = ~wall | ((tv >= 0) & (tu >= 0) & np.isin(tv * n + tu, v * n + u))
    order = np.nonzero(ok)[0][np.argsort(cost[ok], kind="stable")]
    _, first = np.unique(v[order], return_index=True)          # the cheapest candidate of each v
    order = order[np.sort(first)]
    locked = np.zeros(n, bool)
    ptr, idx = A.indptr, A.indices
    sel_v, sel_u = [], []
    for i in order.tolist():
        group = [(int(v[i]), int(u[i]))] + ([(int(tv[i]), int(tu[i]))] if wall[i] else [])
        if any(locked[x] or locked[idx[ptr[x]:ptr[x + 1]]].any() for x, _ in group):
            continue
        for x, y in group:
            locked[x] = True
            locked[idx[ptr[x]:ptr[x + 1]]] = True
            sel_v.append(x)
            sel_u.append(y)
    return sel_v, sel_u


def _flip_edges(cell_args, V, F, is_cap, flags, chord_of) -> tuple[np.ndarray, list]:
    """Flip surface edges (a, b) -> (x, y) where that lowers the larger chord error of the two faces
    (by 2 % at least, so flips never cycle); the new edge may not exist yet nor lie in a wall.
    Returns the faces and the vertices of the flipped edges' faces."""
    kind, form, c, a = cell_args
    n = len(V)
    core = np.nonzero(~is_cap)[0]
    Fc = F[core]
    A_, B_, X_ = Fc.ravel(), Fc[:, [1, 2, 0]].ravel(), Fc[:, [2, 0, 1]].ravel()
    fidx = np.repeat(core, 3)
    k = _edge_keys(A_, B_, n)
    o = np.argsort(k, kind="stable")
    pair = np.nonzero(k[o][1:] == k[o][:-1])[0]
    i1, i2 = o[pair], o[pair + 1]
    x, y, f1, f2 = X_[i1], X_[i2], fidx[i1], fidx[i2]
    all_keys = np.unique(_edge_keys(F.ravel(), F[:, [1, 2, 0]].ravel(), n))
    ok = (x != y) & ~np.isin(_edge_keys(x, y, n), all_keys) & ~(flags[x] & flags[y]).any(axis=1)
    N1, N2 = np.stack([A_[i1], y, x], axis=1), np.stack([B_[i1], x, y], axis=1)
    for N, fo in ((N1, f1), (N2, f2)):
        T, To = V[N], V[F[fo]]
        nn = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
        no = np.cross(To[:, 1] - To[:, 0], To[:, 2] - To[:, 0])
        ok &= (np.linalg.norm(nn, axis=1) > 1e-12 * a * a) & (np.einsum("ij,ij->i", nn, no) > 0)
    old = np.maximum(chord_of(F[f1]), chord_of(F[f2]))
    new = np.full(len(old), np.inf)
    if ok.any():
        new[ok] = np.maximum(chord_of(N1[ok]), chord_of(N2[ok]))
    cand = np.nonzero(new < 0.98 * old)[0]
    used, new_edges, done = np.zeros(len(F), bool), set(), []
    for i in cand[np.argsort(new[cand] - old[cand], kind="stable")]:
        e = int(_edge_keys(x[i], y[i], n))
        if used[f1[i]] or used[f2[i]] or e in new_edges:
            continue
        used[f1[i]] = used[f2[i]] = True
        new_edges.add(e)
        F[f1[i]], F[f2[i]] = N1[i], N2[i]
        done += [int(A_[i1[i]]), int(B_[i1[i]]), int(x[i]), int(y[i])]
    return F, done


def decimate_cell(kind: str, form: str, c: float, period: float, V: np.ndarray, F: np.ndarray,
                  wall_of_face: np.ndarray, tol_mm: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """The closed cell mesh (``V`` (n, 3) mm with walls snapped, ``F`` (m, 3), ``wall_of_face`` as
    :func:`_periodic_map` gives) thinned to the chord tolerance ``tol_mm``; returns (V, F, record).

    Rounds of edge flips (:func:`_flip_edges`) and independent half-edge collapses
    (:func:`_collapse_candidates`, :func:`_select_collapses`) until none is left. The result's
    vertices are a subset of the input's."""
    from scipy.sparse import coo_matrix

    cell_args = (kind, form, float(c), float(period))
    V = np.asarray(V, np.float64)
    F = np.array(F, np.int64)
    is_cap = np.asarray(wall_of_face) >= 0
    flags = _wall_flags(V, period)
    twins = _twins(V, flags)
    chord_of = _ChordCache(kind, form, c, period, V, flags)
    rounds = flips = collapses = 0
    active = np.ones(len(V), bool)
    for rounds in range(1, tol.TPMS_DECIMATE_MAX_ROUNDS + 1):
        F, flipped = _flip_edges(cell_args, V, F, is_cap, flags, chord_of)
        v, u, cost, A = _collapse_candidates(cell_args, V, F, is_cap, flags, tol_mm, chord_of, active)
        sel_v, sel_u = _select_collapses(v, u, cost, A, flags, twins)
        flips, collapses = flips + len(flipped) // 4, collapses + len(sel_v)
        if not sel_v and not flipped:
            break
        remap = np.arange(len(V))
        remap[sel_v] = sel_u
        F = remap[F]
        keep = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])
        F, is_cap = F[keep], is_cap[keep]
        # next round tries the vertices that had a valid collapse and the two rings round a change;
        # elsewhere nothing a test depends on has moved
        ring = np.zeros(len(V), bool)
        ring[sel_u + flipped] = True
        B = coo_matrix((np.ones(3 * len(F), np.int32), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=A.shape).tocsr()
        for _ in range(2):
            ring |= (B @ ring + B.T @ ring) > 0
        active = ring
        active[v] = True
        active[sel_v] = False
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return V[used], remap[F], {"rounds": rounds, "collapses": collapses, "flips": flips,
                               "caps": int(is_cap.sum())}


@functools.lru_cache(maxsize=32)
def tpms_cell(kind: str, form: str, period: float, isovalue: float, chord_tolerance_mm: float,
              decimate: bool = True) -> TpmsCell:
    """The unit cell at a given isovalue: the coarsest grid of ``tol.TPMS_CELL_DIVISIONS`` whose
    chord error is within ``chord_tolerance_mm`` (with ``decimate``: within
    ``TPMS_LEVEL_SET_TOL_FRACTION`` of it, searched from 0.9 x the grid the h^2 scaling of the
    coarsest grid within the tolerance predicts; the finest grid within the tolerance when none is),
    then (``decimate``) thinned to the tolerance by :func:`decimate_cell`; raises ConfigError when
    no grid meets it."""
    lo, hi = isovalue_range(kind, form)
    if not lo < isovalue < hi:
        raise ConfigError(f"lattice.tpms.isovalue {isovalue} is outside ({lo:g}, {hi:g}) for a {form} {kind}: "
                          f"one phase would vanish")
    what = f"TPMS {kind} {form} cell (period {period} mm, isovalue {isovalue:.6g})"
    err, not_periodic, met = float("inf"), [], None
    # the decimation picks its vertices among the level set's: a grid finer than the tolerance needs
    # leaves it better ones (fewer triangles and a lower typical error at the same tolerance)
    target = chord_tolerance_mm * (tol.TPMS_LEVEL_SET_TOL_FRACTION if decimate else 1.0)
    grids = tol.TPMS_CELL_DIVISIONS
    if target < chord_tolerance_mm:
        # the chord error goes as the grid step squared: from the coarsest grid within the tolerance
        # (the undecimated cell, usually meshed already by the isovalue solve) skip the grids that
        # cannot reach the target, less 10 % (each level set costs 0.1-0.5 s of Python field calls)
        coarse = tpms_cell(kind, form, period, isovalue, chord_tolerance_mm, False)
        need = 0.9 * coarse.divisions * math.sqrt(max(coarse.chord_error_mm, 1e-300) / target)
        grids = [nd for nd in grids if nd >= min(need, grids[-1])] or [grids[-1]]
        if coarse.divisions not in grids:       # the fallback when no finer grid reaches the target
            met = coarse
    for nd in grids:
        V, F, vol = _mesh_pore_cell(kind, form, isovalue, period, nd)
        try:
            V, wall_of_face, canon, shift = _periodic_map(V, F, period, what)
        except QAError:         # some grids come out unequal on opposite walls: the next one
            not_periodic.append(nd)
            continue
        err = chord_error(kind, form, isovalue, period, V, F[wall_of_face < 0])
        if err <= chord_tolerance_mm:
            met = TpmsCell(kind=kind, form=form, period=float(period), isovalue=float(isovalue), divisions=nd,
                           verts=V, faces=F, wall_of_face=wall_of_face, canon=canon, shift=shift, volume=vol,
                           chord_error_mm=err, chord_tolerance_mm=float(chord_tolerance_mm),
                           triangles_grid=int(len(F)))
            if err <= target:
                break
    if met is not None:         # the grid that met the target, else the finest that met the tolerance
        return _decimated(met, what) if decimate else met
    raise ConfigError(f"{what}: chord error {err:.3g} mm at up to {tol.TPMS_CELL_DIVISIONS[-1]} divisions per period "
                      f"(not periodic at {not_periodic}) is above lattice.tpms.chord_tolerance_mm = "
                      f"{chord_tolerance_mm:g}; raise the tolerance or the period")


def _decimated(cell: TpmsCell, what: str) -> TpmsCell:
    """``cell`` thinned by :func:`decimate_cell`, its walls re-checked periodic, its volume the
    closed decimated mesh's (manifold3d, status checked); ``cell`` itself when the result fails a
    check (recorded in ``decimation``)."""
    a, args = cell.period, (cell.kind, cell.form, cell.isovalue, cell.period)
    V, F, rec = decimate_cell(*args, cell.verts, cell.faces, cell.wall_of_face, cell.chord_tolerance_mm)
    try:
        V, wall_of_face, canon, shift = _periodic_map(V, F, a, what + ", decimated")
        if int(np.count_nonzero(wall_of_face >= 0)) != rec["caps"]:
            raise QAError(f"{what}, decimated: {rec['caps']} cap faces, {np.count_nonzero(wall_of_face >= 0)} in walls")
        man = m3d.Manifold(m3d.Mesh64(vert_properties=np.ascontiguousarray(V), tri_verts=F.astype(np.uint64)))
        if man.status() != m3d.Error.NoError or man.num_tri() != len(F):
            raise QAError(f"{what}, decimated: manifold3d status {man.status().name}")
    except (QAError, RuntimeError, ValueError) as exc:
        return TpmsCell(**{**cell.__dict__, "decimation": {**rec, "applied": False, "reason": str(exc)}})
    err = chord_error(*args, V, F[wall_of_face < 0])
    return TpmsCell(**{**cell.__dict__, "verts": V, "faces": F, "wall_of_face": wall_of_face, "canon": canon,
                       "shift": shift, "volume": float(man.volume()), "chord_error_mm": err,
                       "decimation": {**rec, "applied": True}})


def _secant(target: float, porosity_at, pts: list, history: list, lo: float, hi: float) -> Optional[tuple]:
    """Secant steps from the two points ``pts`` [(c, p), (c, p)] until porosity_at(c) is within
    ``tol.TPMS_POROSITY_SOLVE_TOL`` of ``target``; (c, p) or None. Appends to ``history``."""
    (c0, p0), (c1, p1) = pts
    for _ in range(12):
        if abs(p1 - target) <= tol.TPMS_POROSITY_SOLVE_TOL:
            return c1, p1
        if p1 == p0:
            return None
        c2 = c1 + (target - p1) * (c1 - c0) / (p1 - p0)
        c2 = min(max(c2, lo + 1e-6 * (hi - lo)), hi - 1e-6 * (hi - lo))
        c0, p0, c1 = c1, p1, c2
        p1 = porosity_at(c1)
        history.append((c1, p1))
    return None


def solve_isovalue(kind: str, form: str, period: float, porosity: float, chord_tolerance_mm: float,
                   decimate: bool = True) -> dict:
    """The isovalue whose meshed cell has ``porosity`` (fraction) within ``tol.TPMS_POROSITY_SOLVE_TOL``.

    Quantile first guess (:func:`quadrature_isovalue`), then secant steps on the exact volume of the
    level set's cell (:func:`tpms_cell` undecimated, cheap); with ``decimate`` the secant goes on
    on the decimated cell's exact volume (what is tiled), from the level set's slope. Returns
    ``isovalue``, ``porosity_cell`` (of the cell that is tiled), the first guess and the iterations
    (level set, then decimated)."""
    lo, hi = isovalue_range(kind, form)
    c0 = quadrature_isovalue(kind, form, porosity)
    # porosity falls with c for sheets (thicker walls), rises with it for skeletal
    dc = 0.02 * (hi - lo)
    c1 = c0 + (dc if c0 + dc < hi else -dc)

    def grid(c):
        return tpms_cell(kind, form, period, c, chord_tolerance_mm, False).porosity

    history = [(c0, grid(c0))]
    found = history[0] if abs(history[0][1] - porosity) <= tol.TPMS_POROSITY_SOLVE_TOL else None
    if found is None:
        history.append((c1, grid(c1)))
        found = _secant(porosity, grid, history[-2:], history, lo, hi)
    refined = []
    if found is not None and decimate:
        def decimated(c):
            return tpms_cell(kind, form, period, c, chord_tolerance_mm, True).porosity

        cg, pg = found
        refined.append((cg, decimated(cg)))
        # the level set's previous point, shifted by the decimation's porosity change: its slope
        if len(history) == 1:                   # the first guess hit: one more point for the slope
            history.append((c1, grid(c1)))
        prev = next(h for h in reversed(history) if h[0] != cg)
        bias = refined[0][1] - pg
        found = _secant(porosity, decimated, [(prev[0], prev[1] + bias), refined[0]], refined, lo, hi)
    if found is None:
        raise ConfigError(f"lattice.tpms.porosity {porosity}: no isovalue of the {form} {kind} reaches it within "
                          f"{tol.TPMS_POROSITY_SOLVE_TOL} (tried {[(round(c, 5), round(p, 5)) for c, p in history]}"
                          f"{', decimated ' + str([(round(c, 5), round(p, 5)) for c, p in refined]) if refined else ''}"
                          f"); choose a porosity further from the extremes")
    return {"isovalue": found[0], "porosity_cell": found[1], "first_guess": c0, "iterations": history,
            "iterations_decimated": refined}


def default_chord_tolerance(period_mm: float) -> float:
    """The chord tolerance when lattice.tpms.chord_tolerance_mm is not given, mm:
    ``TPMS_CHORD_TOL_REL`` x period, but not finer than ``TPMS_CHORD_TOL_MIN_MM``."""
    return max(tol.TPMS_CHORD_TOL_REL * float(period_mm), tol.TPMS_CHORD_TOL_MIN_MM)


def estimate_cell_triangles(settings) -> int:
    """Triangles of the unit cell of a TPMS ``LatticeSettings``, estimated before meshing it (no
    level set is run: the scaffold rule's memory is asked when the workflow is planned).

    An upper estimate, ``K x period / chord tolerance``: the decimated cell's K by kind and form;
    with ``lattice.tpms.decimate`` false or a graded lattice (its level set is not decimated) the
    level set's K, and at least its coarsest grid's count. The K are envelopes of measured cells
    (``tolerances.TPMS_MEM_CELL_TRIANGLES_*``).
    """
    tp = settings.tpms
    a = float(tp.period_mm)
    ct = float(tp.chord_tolerance_mm if tp.chord_tolerance_mm is not None else default_chord_tolerance(a))
    if tp.decimate and tp.grading is None:
        return int(math.ceil(tol.TPMS_MEM_CELL_TRIANGLES_K_DECIMATED[(settings.kind, tp.form)] * a / ct))
    return int(max(math.ceil(tol.TPMS_MEM_CELL_TRIANGLES_K_LEVEL_SET * a / ct),
                   tol.TPMS_MEM_CELL_TRIANGLES_MIN_LEVEL_SET))


def cell_args(settings) -> tuple:
    """``(kind, form, period mm, porosity, isovalue, chord tolerance mm, decimate)`` of a TPMS
    ``LatticeSettings``: what its unit cell depends on (the chord tolerance's default filled in)."""
    tp = settings.tpms
    a = float(tp.period_mm)
    ct = float(tp.chord_tolerance_mm if tp.chord_tolerance_mm is not None else default_chord_tolerance(a))
    return settings.kind, tp.form, a, tp.porosity, tp.isovalue, ct, bool(tp.decimate)


def cell_for_settings(settings) -> tuple[TpmsCell, dict]:
    """The unit cell of a TPMS ``LatticeSettings`` (``kind`` and ``tpms``) and its isovalue record."""
    return _cell_for(*cell_args(settings))


@functools.lru_cache(maxsize=16)
def _cell_for(kind, form, a, porosity, isovalue, ct, decimate=True) -> tuple[TpmsCell, dict]:
    if kind not in KINDS:
        raise ConfigError(f"lattice.kind {kind!r}: TPMS kinds are {', '.join(KINDS)}")
    if isovalue is not None:
        c, solve = float(isovalue), {"isovalue": float(isovalue), "method": "given"}
    else:
        solve = solve_isovalue(kind, form, a, float(porosity), ct, decimate)
        solve["method"] = ("quantile of g on a %d^3 grid, then secant steps on the meshed cell's exact volume to "
                           "within %g%s" % (tol.TPMS_QUADRATURE_SAMPLES, tol.TPMS_POROSITY_SOLVE_TOL,
                                            " (level-set cell, then the decimated cell)" if decimate else ""))
        for key in ("iterations", "iterations_decimated"):
            solve[key] = [[float(x), float(y)] for x, y in solve[key]]
        c = solve["isovalue"]
    return tpms_cell(kind, form, a, c, ct, decimate), solve


# --------------------------------------------------------------------------- tiling


@dataclass
class PeriodicTiling:
    """Welded copies of a :class:`TpmsCell` in a set of cells (lattice frame)."""

    vertices: np.ndarray
    faces: np.ndarray
    cell_of_face: np.ndarray      # cell row of each face
    cap_wall: np.ndarray          # (F,) wall of a cap face (an open wall's), -1 for the surface


def _node(origin: np.ndarray, a: float, q: np.ndarray) -> np.ndarray:
    """Node positions origin + a*q, always with the same arithmetic so copies agree bit for bit."""
    return origin[None, :] + a * q.astype(np.float64)


def tile_periodic(cell: TpmsCell, cells: np.ndarray, origin: np.ndarray, *, caps: bool = True) -> PeriodicTiling:
    """Copy the cell into ``cells`` ((N, 3) integer indices, unique) and weld the copies.

    A vertex is keyed by (its canonical cell ``q + shift``, its canonical cell-local vertex), so a
    vertex on a wall, an edge or a corner gets one id however many cells share it, and its position
    ``origin + a * (q + shift) + verts[canon]`` is computed once. Caps on walls shared by two tiled
    cells are dropped (the same polygon from both sides); with ``caps`` the walls without a tiled
    neighbour keep theirs (a closed solid), else they are left open for :func:`glue_tilings`.
    """
    cells = np.asarray(cells, dtype=np.int64)
    if len(cells) == 0:
        raise ValueError("no cells to tile")
    a = cell.period
    lo = cells.min(axis=0) - 1
    shape = cells.max(axis=0) - lo + 2
    rel = cells - lo
    occ = np.zeros(tuple(shape), bool)
    occ[tuple(rel.T)] = True
    base = np.unique(cell.canon)
    local = np.full(len(cell.verts), -1, np.int64)
    local[base] = np.arange(len(base))
    nb = len(base)
    # faces kept per cell: the surface always, a cap when its wall has no tiled neighbour (caps=True)
    wf = cell.wall_of_face
    keep = np.repeat((wf < 0)[None, :], len(cells), axis=0)
    for w in range(6):
        ax, side = divmod(w, 2)
        step = np.zeros(3, np.int64)
        step[ax] = 1 if side else -1
        nbr = rel + step
        has = occ[tuple(nbr.T)]
        if caps:
            keep[:, wf == w] = ~has[:, None]
    rows, fidx = np.nonzero(keep)
    del keep
    F = cell.faces[fidx]                                          # (M, 3) local ids
    # canonical cell of each corner, as a linear grid index: the cell's plus its vertex's shift
    # (linear, so no (M, 3, 3) array of cell indices is built)
    cell_lin = (rel[:, 0] * shape[1] + rel[:, 1]) * shape[2] + rel[:, 2]
    shift_lin = (cell.shift[:, 0] * shape[1] + cell.shift[:, 1]) * shape[2] + cell.shift[:, 2]
    lin = (cell_lin[rows][:, None] + shift_lin[F]).reshape(-1)
    # vertex ids in the order of the key (canonical cell, local vertex), as a sort would give them,
    # by two dense tables (cells of the grid, then vertices of the cells used) instead of a sort
    used_cell = np.zeros(int(np.prod(shape)), bool)
    used_cell[lin] = True
    canon_lin = np.flatnonzero(used_cell)
    cid = np.cumsum(used_cell, dtype=np.int64) - 1
    del used_cell
    key = cid[lin]
    del cid, lin
    key *= nb
    key += local[cell.canon][F].reshape(-1)
    used = np.zeros(len(canon_lin) * nb, bool)
    used[key] = True
    uniq = np.flatnonzero(used)
    vid = np.cumsum(used, dtype=np.int64) - 1
    del used
    faces = vid[key].reshape(-1, 3)
    del vid, key
    qv = np.stack(np.unravel_index(canon_lin[uniq // nb], tuple(shape)), axis=1) + lo
    verts = _node(np.asarray(origin, float), a, qv) + cell.verts[base[uniq % nb]]
    return PeriodicTiling(vertices=verts, faces=faces, cell_of_face=rows, cap_wall=wf[fidx])


def well_composed(mask: np.ndarray) -> np.ndarray:
    """``mask`` (3-D bool cell grid) with cells added until no 2x2 or 2x2x2 block is critical.

    Copies of a TPMS cell meet along cube edges and corners (the Cartesian channels never reach
    them): two cells touching only along an edge (a 2x2 block holding one diagonal), or only at a
    corner, or around two antipodal empty cells of a 2x2x2 block, would pinch the tiled surface
    into a non-manifold edge or vertex. Filling such blocks (the set only grows, within its bounding
    box) leaves a well-composed set whose tiling is a 2-manifold. For the Boolean part that is free:
    an added cell outside the prosthesis removes nothing, one inside goes through the Boolean.
    """
    m = np.pad(np.asarray(mask, bool), 1)
    for _ in range(10_000):
        fill = np.zeros_like(m)
        c = [[[m[i:m.shape[0] - 1 + i, j:m.shape[1] - 1 + j, k:m.shape[2] - 1 + k] for k in (0, 1)] for j in (0, 1)]
             for i in (0, 1)]
        crit = np.zeros(c[0][0][0].shape, bool)
        for ax in range(3):                       # a 2x2 diagonal in the plane normal to ax, at either layer
            for layer in (0, 1):
                def at(u, v):
                    idx = [0, 0, 0]
                    others = [d for d in range(3) if d != ax]
                    idx[ax], idx[others[0]], idx[others[1]] = layer, u, v
                    return c[idx[0]][idx[1]][idx[2]]
                d1 = at(0, 0) & at(1, 1) & ~at(0, 1) & ~at(1, 0)
                d2 = at(0, 1) & at(1, 0) & ~at(0, 0) & ~at(1, 1)
                crit |= d1 | d2
        total = sum(c[i][j][k].astype(np.int8) for i in (0, 1) for j in (0, 1) for k in (0, 1))
        for i, j, k in ((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)):
            pair = c[i][j][k] & c[1 - i][1 - j][1 - k]
            gap = ~c[i][j][k] & ~c[1 - i][1 - j][1 - k]
            crit |= ((total == 2) & pair) | ((total == 6) & gap)
        if not crit.any():
            return m[1:-1, 1:-1, 1:-1]
        for i in (0, 1):
            for j in (0, 1):
                for k in (0, 1):
                    fill[i:m.shape[0] - 1 + i, j:m.shape[1] - 1 + j, k:m.shape[2] - 1 + k] |= crit
        m |= fill
    raise QAError("TPMS lattice: the cell set did not become well-composed")   # pragma: no cover


#: Step to the neighbour across wall w = 2 * axis + side (side 0: -, 1: +).
WALL_STEPS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], np.int64)


# --------------------------------------------------------------------------- graded porosity


def smoothstep(u):
    """3u^2 - 2u^3 on u clipped to [0, 1]: 0 and 1 with zero slope at both ends (C1 grading)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class GradedField:
    """Porosity p(d) and isovalue c(d) of a graded TPMS, d the distance from the cut faces.

    ``normals`` (J, 3) unit, pointing into the part, and ``offsets`` (J,): d_j(x) = n_j . x - o_j in
    the lattice frame; d = max(0, min_j d_j). ``table_c`` (1025,) the isovalue at u = d / ramp on a
    uniform grid of [0, 1] (linear between), from the unit cell's solved porosity-isovalue relation."""

    kind: str
    form: str
    period: float
    origin: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    ramp_mm: float
    porosity_near: float
    porosity_far: float
    table_c: np.ndarray
    divisions: int
    chord_tolerance_mm: float
    relation: tuple          # ((porosity, isovalue), ...) solved on meshed cells

    def distance(self, points: np.ndarray) -> np.ndarray:
        d = np.asarray(points, float) @ self.normals.T - self.offsets[None, :]
        return np.maximum(d.min(axis=1), 0.0)

    def porosity(self, d) -> np.ndarray:
        return self.porosity_near + (self.porosity_far - self.porosity_near) * smoothstep(np.asarray(d) / self.ramp_mm)

    def isovalue(self, d) -> np.ndarray:
        u = np.clip(np.asarray(d, float) / self.ramp_mm, 0.0, 1.0) * (len(self.table_c) - 1)
        return np.interp(u, np.arange(len(self.table_c)), self.table_c)

    def pore_values(self, points: np.ndarray) -> np.ndarray:
        """The graded pore field (positive in the pore phase) at ``points`` (m, 3), lattice frame."""
        g = implicit(self.kind, np.asarray(points, float) - self.origin, self.period)
        return pore_field(self.kind, self.form, g, self.isovalue(self.distance(points)))

    def scalar_sdf(self):
        """The same field as the scalar callable of manifold3d's level set (coordinates wrapped as in
        :func:`_scalar_pore_sdf`, so the TPMS phase is the tiled lattice's)."""
        m = 4096 * int(self.divisions)
        q = self.period / m
        k = 2.0 * math.pi / m
        ox, oy, oz = (float(v) for v in self.origin)
        nrm = [tuple(float(v) for v in n) for n in self.normals]
        off = [float(o) for o in self.offsets]
        tab = [float(v) for v in self.table_c]
        last = len(tab) - 1
        inv_ramp = 1.0 / self.ramp_mm
        sin, cos = math.sin, math.cos
        kind, sheet = self.kind, self.form == "sheet"

        def sdf(x, y, z):
            d = min(n[0] * x + n[1] * y + n[2] * z - o for n, o in zip(nrm, off))
            u = min(max(d * inv_ramp, 0.0), 1.0) * last
            i = min(int(u), last - 1)
            c = tab[i] + (u - i) * (tab[i + 1] - tab[i])
            X = k * (int(round((x - ox) / q)) % m)
            Y = k * (int(round((y - oy) / q)) % m)
            Z = k * (int(round((z - oz) / q)) % m)
            if kind == "gyroid":
                g = sin(X) * cos(Y) + sin(Y) * cos(Z) + sin(Z) * cos(X)
            elif kind == "schwarz_p":
                g = cos(X) + cos(Y) + cos(Z)
            else:
                sx, sy, sz, cx, cy, cz = sin(X), sin(Y), sin(Z), cos(X), cos(Y), cos(Z)
                g = sx * sy * sz + sx * cy * cz + cx * sy * cz + cx * cy * sz
            return abs(g) - c if sheet else c - g
        return sdf


def graded_field(settings, origin: np.ndarray, R: np.ndarray, centroid: np.ndarray) -> GradedField:
    """The :class:`GradedField` of a TPMS ``LatticeSettings`` with ``tpms.grading``, in the lattice
    frame (columns of ``R``: lattice axes in world); planes are oriented towards ``centroid`` (world)."""
    tp, gr = settings.tpms, settings.tpms.grading
    a = float(tp.period_mm)
    ct = float(tp.chord_tolerance_mm if tp.chord_tolerance_mm is not None else default_chord_tolerance(a))
    normals, offsets = [], []
    for pl in gr.planes:
        n, p = np.asarray(pl.normal, float), np.asarray(pl.point, float)
        if n @ (np.asarray(centroid, float) - p) < 0:
            n = -n
        normals.append(R.T @ n)
        offsets.append(float((R.T @ n) @ (R.T @ p)))
    lo, hi = sorted((float(gr.porosity_near), float(gr.porosity_far)))
    nodes = np.linspace(lo, hi, tol.TPMS_GRADING_NODES)
    rel, divisions = [], 0
    for p in nodes:
        # the level set meshes the graded field on the cells' grid: the relation of the undecimated cells
        cell, solve = _cell_for(settings.kind, tp.form, a, float(p), None, ct, False)
        rel.append((float(cell.porosity), float(cell.isovalue)))
        divisions = max(divisions, cell.divisions)
    por, iso = np.array(rel).T
    order = np.argsort(por)
    u = np.linspace(0.0, 1.0, 1025)
    p_u = gr.porosity_near + (gr.porosity_far - gr.porosity_near) * smoothstep(u)
    # the relation is monotone and smooth; between its nodes the isovalue is interpolated linearly
    table_c = np.interp(p_u, por[order], iso[order])
    return GradedField(kind=settings.kind, form=tp.form, period=a, origin=np.asarray(origin, float),
                       normals=np.array(normals), offsets=np.array(offsets), ramp_mm=float(gr.ramp_mm),
                       porosity_near=float(gr.porosity_near), porosity_far=float(gr.porosity_far), table_c=table_c,
                       divisions=int(divisions), chord_tolerance_mm=ct, relation=tuple(rel))


def graded_pore_mesh(field: GradedField, lo: np.ndarray, hi: np.ndarray) -> tuple[m3d.Manifold, dict]:
    """The pore phase of the graded field over the box [lo, hi] grown by three grid steps (lattice
    frame mm): one manifold3d level set at the finest grid the cells of its porosity range needed;
    its chord error is measured on the triangles off the box walls (numerical gradient of the
    graded field). Returns the Manifold and a record."""
    h = field.period / field.divisions
    # the tiled cells' grid (nodes origin - a/2 + i h), so a uniform grading meshes as the cell does
    base = field.origin - 0.5 * field.period
    lo = base + h * (np.floor((np.asarray(lo, float) - base) / h) - 3)
    hi = base + h * (np.ceil((np.asarray(hi, float) - base) / h) + 3)
    man = m3d.Manifold.level_set(field.scalar_sdf(), list(lo) + list(hi), h * (1.0 - 1e-9), 0.0, 1e-3 * h)
    if man.status() != m3d.Error.NoError or man.is_empty():
        raise QAError(f"graded TPMS: level set failed ({man.status().name})")
    mesh = man.to_mesh64()
    V = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    F = np.asarray(mesh.tri_verts).astype(np.int64).reshape(-1, 3)
    T = V[F]
    # the level set closes its surface within the two outer grid steps of its box (seen: 1.6 steps),
    # which the part never reaches (three steps off): not the TPMS surface, never in the scaffold
    wall = np.zeros(len(F), bool)
    for ax in range(3):
        wall |= np.any((T[:, :, ax] < lo[ax] + 2.01 * h) | (T[:, :, ax] > hi[ax] - 2.01 * h), axis=1)
    T = T[~wall]
    # a fixed-seed sample of the triangles: the graded field is evaluated 7 times per point
    pick = np.random.default_rng(0).choice(len(T), size=min(len(T), tol.TPMS_GRADED_ERROR_SAMPLE), replace=False)
    err = _graded_chord_error(field, T[np.sort(pick)])
    return man, {"divisions_per_period": field.divisions, "grid_step_mm": h, "triangles": int(len(F)),
                 "chord_error_mm": err, "chord_error_sample_triangles": int(len(pick)),
                 "chord_tolerance_mm": field.chord_tolerance_mm}


def _graded_chord_error(field: GradedField, T: np.ndarray, chunk: int = 200_000) -> float:
    w = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [2, 1, 0],
                  [0, 2, 1], [1, 0, 2]], float)
    w /= w.sum(axis=1, keepdims=True)
    worst, eps = 0.0, 1e-5 * field.period
    for s in range(0, len(T), chunk):
        P = np.einsum("sj,fjk->fsk", w, T[s:s + chunk]).reshape(-1, 3)
        f = field.pore_values(P)
        grad = np.stack([(field.pore_values(P + eps * e) - field.pore_values(P - eps * e)) / (2 * eps)
                         for e in np.eye(3)], axis=1)
        worst = max(worst, float(np.max(np.abs(f) / np.maximum(np.linalg.norm(grad, axis=1), 1e-12))))
    return worst
