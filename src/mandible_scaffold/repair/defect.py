"""The defect region to rebuild (paper §3.2, Fig. 3), and geometry along the arch between two cuts.

A segmental resection is planned as two planes, each through a point on the bone. The slab
between two such planes, extended, can reach bone far from the resection (the other side of
the arch, the opposite ramus). The region is therefore

    wedge(plane 1, plane 2)  ∩  envelope

where the wedge is the intersection of the two half-spaces that contain the other plane's
point, and the envelope is local to the segment: the stump cross-sections, scaled and grown,
swept along a C1 Hermite curve of the arch from one cut to the other (tangents continued from
the stumps), as a union of convex pieces. Any bone component inside the wedge that touches the
envelope (the segment itself on an intact mesh, the mirror's segment during repair) is added as
its convex hull, so the region always holds the whole bone of the segment and nothing else.

The same sweep, without scaling, is the loft used to bridge midline defects (:mod:`repair`).
All coordinates are LPS mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import trimesh

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import ConfigError, InputError, QAError
from mandible_scaffold.meshqa import manifold_refusals, shells

# --------------------------------------------------------------------------- manifold helpers


def to_manifold(mesh: trimesh.Trimesh, what: str):
    """trimesh -> manifold3d.Manifold, validated (``is_volume`` and ``status()``)."""
    import manifold3d as m3

    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{what}: not a triangle mesh (or empty)")
    if not mesh.is_volume:
        raise QAError(f"{what}: mesh is not a closed, consistently oriented volume "
                      f"(watertight={mesh.is_watertight}, winding={mesh.is_winding_consistent}); "
                      "cannot use it in a Boolean")
    try:
        man = m3.Manifold(m3.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                                  tri_verts=np.asarray(mesh.faces, np.uint32)))
    except manifold_refusals() as exc:   # manifold3d 4 raises where 3.x set status()
        raise QAError(f"{what}: manifold3d refuses the mesh ({exc}); it is not a valid solid") from None
    check_manifold(man, what)
    return man


def check_manifold(man, what: str):
    import manifold3d as m3

    st = man.status()
    if st != m3.Error.NoError:
        raise QAError(f"{what}: manifold3d refuses the mesh ({st.name}); it is not a valid solid")
    return man


def to_trimesh(man) -> trimesh.Trimesh:
    m = man.to_mesh()
    mesh = trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3].astype(float), np.asarray(m.tri_verts), process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- cross-sections


def _plane_basis(n):
    n = unit(n)
    a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = unit(a - (a @ n) * n)
    return u, np.cross(n, u)


def _loop_polygon_contains(loop2d, p2d) -> bool:
    from matplotlib.path import Path as MPath

    return bool(MPath(loop2d).contains_point(p2d))


def _point_loop_distance(loop3d, p) -> float:
    a = loop3d
    b = np.roll(loop3d, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def section_loops(mesh: trimesh.Trimesh, origin, normal) -> list[np.ndarray]:
    """Closed cross-section loops of ``mesh`` in a plane, each (m, 3) without repeated end point."""
    path = mesh.section(plane_origin=np.asarray(origin, float), plane_normal=unit(normal))
    if path is None:
        return []
    loops = []
    for d in path.discrete:
        d = np.asarray(d, float)
        if len(d) > 3 and np.allclose(d[0], d[-1]):
            d = d[:-1]
        if len(d) >= 3:
            loops.append(d)
    return loops


def loop_area(loop3d, normal) -> float:
    u, w = _plane_basis(normal)
    q = np.c_[loop3d @ u, loop3d @ w]
    x, y = q[:, 0], q[:, 1]
    return 0.5 * float(np.abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def area_share_behind(loop3d, normal, point, plane_normal) -> float:
    """Share (0..1) of the area inside a planar loop (in the plane of ``normal``) that lies behind
    another plane (through ``point``, ``plane_normal``): where ``(x - point) . plane_normal < 0``.

    The polygon is clipped by the line where the two planes meet (one Sutherland-Hodgman pass, whose
    area is exact for a non-convex polygon too: the extra edges it leaves run along the line).
    """
    loop3d = np.asarray(loop3d, float)
    m = unit(plane_normal)
    u, w = _plane_basis(normal)
    xy = np.c_[loop3d @ u, loop3d @ w]
    s = (loop3d - np.asarray(point, float)) @ m

    def area(q):
        return 0.5 * abs(float(np.dot(q[:, 0], np.roll(q[:, 1], -1)) - np.dot(q[:, 1], np.roll(q[:, 0], -1))))

    total = area(xy)
    if total <= 0:
        return 0.0
    kept = []
    for k in range(len(xy)):
        j = (k + 1) % len(xy)
        if s[k] >= 0:
            kept.append(xy[k])
        if (s[k] >= 0) != (s[j] >= 0):
            t = s[k] / (s[k] - s[j])
            kept.append(xy[k] + t * (xy[j] - xy[k]))
    front = area(np.asarray(kept)) if len(kept) >= 3 else 0.0
    return float(np.clip(1.0 - front / total, 0.0, 1.0))


def pick_loop(loops, point, normal, max_dist: float) -> Optional[np.ndarray]:
    """The loop containing ``point`` (projected; the outermost if nested), else the nearest within max_dist."""
    if not loops:
        return None
    u, w = _plane_basis(normal)
    p2 = np.array([point @ u, point @ w])
    containing = [lp for lp in loops if _loop_polygon_contains(np.c_[lp @ u, lp @ w], p2)]
    if containing:
        return max(containing, key=lambda lp: loop_area(lp, normal))
    dists = [_point_loop_distance(lp, point) for lp in loops]
    k = int(np.argmin(dists))
    return loops[k] if dists[k] <= max_dist else None


def loop_gaps(a, b, spacing_mm: float = 0.1) -> np.ndarray:
    """Distances (mm) from the vertices of loop ``a`` (m, 3) to the closed polyline of loop ``b``,
    densified to ``spacing_mm`` (so a long edge of ``b`` is not read as a gap)."""
    from scipy.spatial import cKDTree

    b = np.asarray(b, float)
    seg = np.roll(b, -1, axis=0) - b
    k = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / spacing_mm).astype(int))
    t = np.concatenate([np.arange(m) / m for m in k])
    dense = np.repeat(b, k, axis=0) + t[:, None] * np.repeat(seg, k, axis=0)
    return cKDTree(dense).query(np.asarray(a, float))[0]


def resample_loop(loop3d, n: int) -> np.ndarray:
    """Resample a closed loop to ``n`` points evenly spaced by arc length."""
    closed = np.vstack([loop3d, loop3d[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    t = np.linspace(0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, closed[:, k]) for k in range(3)], axis=1)


@dataclass
class StumpSection:
    """A stump's cross-section next to a resection plane."""

    index: int                 # 0 or 1: which plane
    point: np.ndarray          # the resection point given (LPS)
    normal: np.ndarray         # unit normal of the plane, pointing into the region
    loop: np.ndarray           # (m, 3) section loop, taken ``offset`` mm into the stump
    centroid: np.ndarray       # (3,) centroid of the loop projected onto the plane
    tangent: np.ndarray        # unit arch direction at the cut, pointing into the region
    radius: float              # RMS distance of the loop from its centroid, mm


ONE_STUMP_HINT = ("If the resection leaves only one stump (ramus, angle, condyle or the whole half behind a "
                  "body cut removed), give only the plane at the remaining stump and defect.side: left or right.")


def stump_section(mesh, point, normal_in, index: int, settings, *, offset=tol.DEFECT_SECTION_OFFSET_MM,
                  tangent_length=12.0, what="defect.planes", one_stump=False) -> StumpSection:
    """Cross-section of the bone cut by a plane near its point, and the arch tangent there."""
    point = np.asarray(point, float)
    n = unit(normal_in)
    name = f"{what}[{index}]"
    hint = "" if one_stump or what != "defect.planes" else " " + ONE_STUMP_HINT
    loops = section_loops(mesh, point - offset * n, n)
    if not loops:
        raise InputError(f"{name} (point {np.round(point, 1).tolist()}, normal {np.round(n, 3).tolist()}) "
                         "misses the mandible: the plane cuts no bone at all. Put the point on the bone "
                         "where the resection cuts it." + hint)
    loop = pick_loop(loops, point, n, settings.max_point_distance_mm)
    if loop is None:
        raise InputError(f"{name}: the plane cuts the mandible, but not near its point "
                         f"{np.round(point, 1).tolist()} (no bone section within "
                         f"defect.max_point_distance_mm = {settings.max_point_distance_mm} mm); "
                         "put the point on the bone where the resection cuts it." + hint)
    loop = loop + offset * n  # onto the plane itself
    res = resample_loop(loop, 128)
    centroid = res.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((res - centroid) ** 2, axis=1))))
    # arch tangent: centroids of sections further into the stump
    cents = [centroid]
    prev = centroid
    for d in np.linspace(offset + 2.0, offset + tangent_length, 5):
        lps = section_loops(mesh, point - d * n, n)
        if not lps:
            break
        cs = [resample_loop(lp, 64).mean(axis=0) for lp in lps]
        k = int(np.argmin([np.linalg.norm(c - prev) for c in cs]))
        if np.linalg.norm(cs[k] - prev) > 0.6 * (tangent_length / 4) + radius:
            break
        prev = cs[k]
        cents.append(prev)
    tangent = n
    if len(cents) >= 3:
        c = np.asarray(cents)
        _, _, vt = np.linalg.svd(c - c.mean(axis=0))
        t = vt[0] * np.sign(vt[0] @ n)
        if t @ n > 0.3:  # a plausible continuation (< 72 deg from the plane normal)
            tangent = unit(t)
    return StumpSection(index, point, n, res, centroid, tangent, radius)


# --------------------------------------------------------------------------- arch curve and sweep


def hermite_curve(p0, t0, p1, t1, s, scale=None):
    """Cubic Hermite curve from p0 (tangent t0) to p1 (tangent t1) at parameters ``s``.

    Tangent magnitudes are the chord length times ``scale`` (default: 1/cos²(θ/4), θ the turn
    between the end tangents, which reproduces a circular arc closely). Outside [0, 1] the
    curve continues along the end tangents (C1). Returns (points, unit tangents).
    """
    s = np.asarray(s, float)[:, None]
    if scale is None:
        # a circular arc turning by theta is matched best by tangents of chord / cos^2(theta / 4)
        theta = float(np.arccos(np.clip(unit(t0) @ unit(t1), -1, 1)))
        scale = 1.0 / np.cos(theta / 4) ** 2
    L = float(np.linalg.norm(np.subtract(p1, p0))) * scale
    m0, m1 = unit(t0) * L, unit(t1) * L
    sc = np.clip(s, 0, 1)
    h00, h10, h01, h11 = 2 * sc**3 - 3 * sc**2 + 1, sc**3 - 2 * sc**2 + sc, -2 * sc**3 + 3 * sc**2, sc**3 - sc**2
    pts = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
    d00, d10, d01, d11 = 6 * sc**2 - 6 * sc, 3 * sc**2 - 4 * sc + 1, -6 * sc**2 + 6 * sc, 3 * sc**2 - 2 * sc
    der = d00 * p0 + d10 * m0 + d01 * p1 + d11 * m1
    pts = np.where(s < 0, p0 + s * m0, np.where(s > 1, p1 + (s - 1) * m1, pts))
    der = np.where(s < 0, m0, np.where(s > 1, m1, der))
    return pts, unit(der)


def rotation_minimizing_frames(pts, tangents, u0):
    """Double-reflection rotation-minimising frames (Wang et al. 2008) along a polyline."""
    u = [unit(u0 - (u0 @ tangents[0]) * tangents[0])]
    for i in range(len(pts) - 1):
        v1 = pts[i + 1] - pts[i]
        c1 = v1 @ v1
        if c1 < 1e-18:
            u.append(u[-1])
            continue
        rL = u[-1] - (2 / c1) * (v1 @ u[-1]) * v1
        tL = tangents[i] - (2 / c1) * (v1 @ tangents[i]) * v1
        v2 = tangents[i + 1] - tL
        c2 = v2 @ v2
        un = rL - (2 / c2) * (v2 @ rL) * v2 if c2 > 1e-18 else rL
        un = un - (un @ tangents[i + 1]) * tangents[i + 1]
        u.append(unit(un))
    u = np.asarray(u)
    return u, np.cross(tangents, u)


def _local_coords(loop, origin, T, u, w, n_points):
    """Loop in the frame (u, w, T) at ``origin``, resampled with a consistent start and winding."""
    q = loop - origin
    a, b = q @ u, q @ w
    area = 0.5 * (np.dot(a, np.roll(b, -1)) - np.dot(b, np.roll(a, -1)))
    if area < 0:
        loop = loop[::-1]
    res = resample_loop(loop, 4 * n_points)
    q = res - origin
    a, b = q @ u, q @ w
    # start where the loop crosses the +u ray from its centre (the top, for u ~ superior)
    ang = np.abs(np.arctan2(b - b.mean(), a - a.mean()))
    k0 = int(np.argmin(ang + 1e3 * (a < a.mean())))
    res = resample_loop(np.roll(res, -k0, axis=0), n_points)
    q = res - origin
    return np.c_[q @ u, q @ w, q @ T]


@dataclass
class Sweep:
    """Sections swept along the arch curve between two stumps."""

    rings: np.ndarray    # (n_sections, n_points, 3)
    curve: np.ndarray    # (n_sections, 3)
    params: np.ndarray   # (n_sections,) curve parameter, 0 and 1 at the stumps


def sweep_sections(sec_a: StumpSection, sec_b: StumpSection, n_sections=40, n_points=96,
                   extend=(0.0, 0.0), scale=1.0, margin=0.0, shrink_ends=0.0, plane_frames=False) -> Sweep:
    """Blend the two stump loops along a C1 Hermite curve of the arch from a to b.

    ``extend`` continues the sweep this many mm beyond each stump (into it) along the end
    tangents, with constant section. ``scale``/``margin`` grow every section about its centre;
    ``shrink_ends`` (mm) shrinks the sections beyond the stumps so a loft end lies strictly inside.
    Section shapes are blended with a C1 smoothstep, so they meet the stumps' shapes exactly.

    Section frames: by default rotation-minimising frames of the curve (each ring perpendicular
    to the curve; a stump loop, planar in its resection plane, is carried with its offsets along
    the curve). With ``plane_frames`` every ring is planar, its plane turning from the first
    resection plane to the second (normals blended with the same smoothstep) and its in-plane
    axis kept "up" (superior, projected): the loops are blended as the 2-D sections they are, so
    a curve pitched against the resection planes does not tilt and shorten the blended sections.
    """
    p0, p1 = sec_a.centroid, sec_b.centroid
    t0, t1 = sec_a.tangent, -sec_b.tangent   # the curve leaves a into the region, enters b leaving it
    L = float(np.linalg.norm(p1 - p0))
    e0, e1 = extend[0] / L, extend[1] / L
    s = np.linspace(0, 1, n_sections)
    s = np.r_[([-e0] if e0 > 0 else []), s, ([1 + e1] if e1 > 0 else [])]
    curve, T = hermite_curve(p0, t0, p1, t1, s)
    up = np.array([0.0, 0.0, 1.0])
    if abs(up @ T[0]) > 0.9:
        up = np.array([0.0, -1.0, 0.0])
    u, w = rotation_minimizing_frames(curve, T, up)
    i0 = int(np.argmin(np.abs(s - 0)))
    i1 = int(np.argmin(np.abs(s - 1)))
    ca = _local_coords(sec_a.loop, curve[i0], T[i0], u[i0], w[i0], n_points)
    cb = _local_coords(sec_b.loop, curve[i1], T[i1], u[i1], w[i1], n_points)
    sc = np.clip(s, 0, 1)
    h = 3 * sc**2 - 2 * sc**3
    if plane_frames:
        na, nb = unit(sec_a.normal), -unit(sec_b.normal)       # both along the travel from a to b
        zup = np.array([0.0, 0.0, 1.0])
        N = unit((1 - h)[:, None] * na + h[:, None] * nb)
        ref = np.where(np.abs(N @ zup)[:, None] > 0.9, np.array([0.0, -1.0, 0.0]), zup)
        u = unit(ref - np.sum(ref * N, axis=1, keepdims=True) * N)
        w = np.cross(N, u)
        T = N
        ca = _local_coords(sec_a.loop, curve[i0], T[i0], u[i0], w[i0], n_points)
        cb = _local_coords(sec_b.loop, curve[i1], T[i1], u[i1], w[i1], n_points)
        ca[:, 2] = 0.0
        cb[:, 2] = 0.0
    rings = []
    for k in range(len(s)):
        c = (1 - h[k]) * ca + h[k] * cb
        ab = c[:, :2] - c[:, :2].mean(axis=0)
        r = np.linalg.norm(ab, axis=1, keepdims=True)
        grow = scale * ab + margin * ab / np.maximum(r, 1e-9)
        if (s[k] < 0 or s[k] > 1) and shrink_ends > 0:
            grow = grow * np.maximum(r - shrink_ends, 0.2 * r) / np.maximum(r, 1e-9)
        c2 = c[:, :2].mean(axis=0) + grow
        rings.append(curve[k] + c2[:, :1] * u[k] + c2[:, 1:2] * w[k] + c[:, 2:3] * T[k])
    return Sweep(np.asarray(rings), curve, s)


def _cap_triangles(ring: np.ndarray) -> np.ndarray:
    """(k, 3) indices into ``ring`` (n, 3) triangulating the polygon it bounds, in the ring's
    best-fit plane. A bone section is not star-shaped (the lingual notch at the symphysis), so a
    fan from its centroid folds over itself there: the ring is triangulated as the polygon it is."""
    import manifold3d as m3

    q = ring - ring.mean(axis=0)
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    xy = np.c_[q @ vt[0], q @ vt[1]]
    area = 0.5 * (np.dot(xy[:, 0], np.roll(xy[:, 1], -1)) - np.dot(xy[:, 1], np.roll(xy[:, 0], -1)))
    if area >= 0:
        return np.asarray(m3.triangulate([xy]), dtype=np.int64)
    n = len(ring)
    tri = np.asarray(m3.triangulate([xy[::-1]]), dtype=np.int64)
    return (n - 1 - tri)[:, ::-1]      # back to the ring's order, same turning as the ring


def loft_mesh(sweep: Sweep) -> trimesh.Trimesh:
    """Closed triangle mesh of a sweep: quads between rings, the end rings capped by polygon
    triangulation (:func:`_cap_triangles`), outward normals."""
    rings = sweep.rings
    ns, npnt, _ = rings.shape
    verts = rings.reshape(-1, 3)
    faces = []
    idx = np.arange(ns * npnt).reshape(ns, npnt)
    for k in range(ns - 1):
        a, b = idx[k], idx[k + 1]
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        faces.append(np.c_[a, a1, b1])
        faces.append(np.c_[a, b1, b])
    # a cap must run against its ring's side faces: the first cap against the ring's order
    # (the side faces hold edges a -> a1), the last one with it (they hold b1 -> b)
    faces.append(idx[0][_cap_triangles(rings[0])][:, ::-1])
    faces.append(idx[-1][_cap_triangles(rings[-1])])
    mesh = trimesh.Trimesh(verts, np.vstack(faces), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def sweep_hull_manifold(sweep: Sweep):
    """Union of the convex hulls of consecutive rings: a solid envelope around the sweep."""
    import manifold3d as m3

    pieces = [m3.Manifold.hull_points(np.vstack([sweep.rings[k], sweep.rings[k + 1]]))
              for k in range(len(sweep.rings) - 1)]
    return m3.Manifold.batch_boolean(pieces, m3.OpType.Add)


# --------------------------------------------------------------------------- region


@dataclass
class DefectRegion:
    """The closed solid to rebuild, with how it was made.

    ``manifold`` (manifold3d) and ``mesh`` (trimesh) are the same closed solid.
    """

    kind: str                                   # "planes", "one_stump" or "box"
    manifold: object
    sections: list = field(default_factory=list)  # [StumpSection, StumpSection] for planes
    core: object = None                         # envelope before the plane cuts (planes only)
    box: Optional[tuple] = None
    position: Optional[int] = None
    side: Optional[str] = None
    info: dict = field(default_factory=dict)
    pieces: list = field(default_factory=list)  # convex pieces of ``core``: (m, 4) hull equations
    side_plane: Optional[tuple] = None          # one_stump: (point, normal into the defect side) of the
                                                # sagittal plane that keeps the other half out

    @property
    def mesh(self) -> trimesh.Trimesh:
        if not hasattr(self, "_mesh"):
            self._mesh = to_trimesh(self.manifold)
        return self._mesh

    @property
    def volume(self) -> float:
        return float(self.manifold.volume())

    def planes(self):
        """[(point, normal into region)] of the resection planes (two, one for one stump, none for a box)."""
        return [(s.point, s.normal) for s in self.sections]

    def grown(self, d: float):
        """The region with its resection faces pushed ``d`` mm outwards (a box: grown on every side)."""
        import manifold3d as m3

        if self.kind == "box":
            lo, hi = np.asarray(self.box[0]) - d, np.asarray(self.box[1]) + d
            return m3.Manifold.cube((hi - lo).tolist()).translate(lo.tolist())
        if self.kind == "one_stump":
            (p, n), (q, m) = self.planes()[0], self.side_plane
            return self.core.trim_by_plane(m.tolist(), float(m @ q)).trim_by_plane(n.tolist(), float(n @ p) - d)
        man = self.core
        for p, n in self.planes():
            man = man.trim_by_plane(n.tolist(), float(n @ p) - d)
        return man

    def contains(self, points, margin: float = 0.0) -> np.ndarray:
        """Points inside the region, or within (about) ``margin`` mm of it.

        Exact for the region itself (half-spaces and convex pieces), the margin offsets every
        face of each convex piece and the resection planes outwards.
        """
        points = np.asarray(points, float)
        if self.kind == "box":
            return np.all((points >= self.box[0] - margin) & (points <= self.box[1] + margin), axis=1)
        if self.kind == "one_stump":
            (p, n), (q, m) = self.planes()[0], self.side_plane
            lo, hi = self.box
            return (((points - p) @ n >= -margin) & ((points - q) @ m >= -margin)
                    & np.all((points >= lo - margin) & (points <= hi + margin), axis=1))
        inside = np.ones(len(points), bool)
        for p, n in self.planes():
            inside &= (points - p) @ n >= -margin
        anyp = np.zeros(len(points), bool)
        for eq in self.pieces:
            todo = np.flatnonzero(inside & ~anyp)
            if not len(todo):
                break
            # a piece may have a thousand faces: (points x faces) in blocks of about 32 MB, not one
            # matrix (a CT sub-grid of 0.6 M voxels took 5 GB)
            step = max(1, _CONTAINS_BLOCK_ELEMENTS // len(eq))
            for s in range(0, len(todo), step):
                t = todo[s:s + step]
                anyp[t] = np.all(points[t] @ eq[:, :3].T + eq[:, 3] <= margin, axis=1)
        return inside & anyp


#: DefectRegion.contains evaluates the hull equations on blocks of at most this many (point, face) pairs.
_CONTAINS_BLOCK_ELEMENTS = 1 << 22


def _hull_equations(points) -> np.ndarray:
    from scipy.spatial import ConvexHull

    return ConvexHull(np.asarray(points, float)).equations   # unit normals, inside: n.x + b <= 0


def _wedge_normals(defect):
    (a, b) = defect.planes
    pa, pb = np.asarray(a.point, float), np.asarray(b.point, float)
    na, nb = unit(a.normal), unit(b.normal)
    sa, sb = (pb - pa) @ na, (pa - pb) @ nb
    for k, (s, plane) in enumerate(((sa, a), (sb, b))):
        if abs(s) < 1.0:
            raise ConfigError(f"defect.planes[{1 - k}].point lies on (within 1 mm of) defect.planes[{k}]: "
                              "the two resection planes do not bound a segment; move a point or turn a plane")
    return pa, np.sign(sa) * na, pb, np.sign(sb) * nb


def _check_cuts_apart(sa: StumpSection, sb: StumpSection) -> None:
    """Refuse two resection planes that meet inside the bone.

    The region is the wedge between the planes, so each cut face must lie on the region's side of
    the other plane. Where a plane passes through the other cut face (a horizontal ramus cut whose
    extension crosses the body's cut face of an angle resection, a body cut behind the ramus's
    anterior border) the part of that face beyond it is neither region nor stump: the region becomes
    a notch, or (when a plane's point lies beyond the other plane) the wedge on the wrong side of it,
    e.g. the upper ramus instead of the angle.
    """
    for face, other in ((sa, sb), (sb, sa)):
        share = area_share_behind(face.loop, face.normal, other.point, other.normal)
        if share > tol.DEFECT_CUT_CROSSING_SHARE:
            raise ConfigError(
                f"defect.planes[{other.index}] (point {np.round(other.point, 1).tolist()}, normal "
                f"{np.round(other.normal, 3).tolist()}) passes through the bone's cut face at "
                f"defect.planes[{face.index}]: {100 * share:.0f} % of that face lies beyond it (at most "
                f"{100 * tol.DEFECT_CUT_CROSSING_SHARE:.0f} %), so the two cuts meet inside the bone and bound no "
                "segment between them. Move or turn a plane so that each cut face lies wholly on the defect's side "
                "of the other: for an angle resection, a body cut in front of the ramus and a ramus cut that "
                "rises forwards to pass above the body's cut face; for a part of the bone that is no segment, "
                "defect.box.")


def build_region(mesh: trimesh.Trimesh, defect, plane: Optional[dict] = None, extra: Sequence = (),
                 *, hole_fill=None) -> DefectRegion:
    """Region to rebuild; ``extra`` meshes (e.g. the mirror model) also contribute their segment."""
    import manifold3d as m3

    lo, hi = mesh.bounds
    if defect.box is not None:
        blo, bhi = np.asarray(defect.box.min_mm, float), np.asarray(defect.box.max_mm, float)
        if np.any(bhi <= lo) or np.any(blo >= hi):
            raise InputError(f"defect.box {defect.box.min_mm}..{defect.box.max_mm} lies outside the mandible's "
                             f"bounds {np.round(lo, 1).tolist()}..{np.round(hi, 1).tolist()} (LPS mm)")
        man = m3.Manifold.cube((bhi - blo).tolist()).translate(blo.tolist())
        region = DefectRegion("box", check_manifold(man, "defect.box"), box=(blo, bhi))
    elif len(defect.planes) == 1:
        region = _one_stump_region(mesh, defect, plane, extra)
    else:
        pa, na, pb, nb = _wedge_normals(defect)
        for k, p in enumerate((pa, pb)):
            if np.any(p < lo - defect.max_point_distance_mm) or np.any(p > hi + defect.max_point_distance_mm):
                raise InputError(f"defect.planes[{k}].point {np.round(p, 1).tolist()} lies outside the mandible's "
                                 f"bounds {np.round(lo, 1).tolist()}..{np.round(hi, 1).tolist()} (LPS mm): "
                                 "are the coordinates in the same frame (LPS mm) as the mesh? " + ONE_STUMP_HINT)
        tl = 12.0 if hole_fill is None else hole_fill.tangent_length_mm
        sa = stump_section(mesh, pa, na, 0, defect, tangent_length=tl)
        sb = stump_section(mesh, pb, nb, 1, defect, tangent_length=tl)
        _check_cuts_apart(sa, sb)
        ext = defect.envelope_margin_mm + 2 * max(sa.radius, sb.radius)
        sw = sweep_sections(sa, sb, n_sections=24, n_points=48, extend=(ext, ext),
                            scale=defect.envelope_scale, margin=defect.envelope_margin_mm)
        core = sweep_hull_manifold(sw)
        pieces = [_hull_equations(np.vstack([sw.rings[k], sw.rings[k + 1]])) for k in range(len(sw.rings) - 1)]
        added = []
        for k, other in enumerate([mesh, *extra]):
            om = to_manifold(other, "original mesh" if k == 0 else f"extra mesh {k}")
            wedge = om.trim_by_plane(na.tolist(), float(na @ pa)).trim_by_plane(nb.tolist(), float(nb @ pb))
            for comp in shells(wedge):
                if comp.volume() < 1.0:
                    continue
                touch = m3.Manifold.batch_boolean([comp, core], m3.OpType.Intersect).volume()
                if touch > 0.05 * comp.volume():
                    hull = comp.hull()
                    added.append(hull)
                    pieces.append(_hull_equations(np.asarray(hull.to_mesh().vert_properties)[:, :3]))
        if added:
            core = m3.Manifold.batch_boolean([core, *added], m3.OpType.Add)
        check_manifold(core, "defect region envelope")
        man = core.trim_by_plane(na.tolist(), float(na @ pa)).trim_by_plane(nb.tolist(), float(nb @ pb))
        check_manifold(man, "defect region")
        if man.is_empty() or man.volume() < 1.0:
            raise ConfigError("defect.planes: the region between the two resection planes is empty; "
                              "the planes' normals or points are inconsistent")
        region = DefectRegion("planes", man, sections=[sa, sb], core=core, pieces=pieces,
                              info={"n_components_added": len(added)})
    # sanity: the region may not hold most of the bone
    for k, other in enumerate([mesh, *extra]):
        om = to_manifold(other, "original mesh" if k == 0 else f"extra mesh {k}")
        inside = m3.Manifold.batch_boolean([om, region.manifold], m3.OpType.Intersect).volume()
        frac = inside / om.volume()
        region.info[f"volume_fraction_{k}"] = float(frac)
        # one stump: the region is by definition up to one half of the (repaired or mirrored) mandible
        limit = defect.max_volume_fraction if region.kind != "one_stump" else max(
            defect.max_volume_fraction, tol.DEFECT_ONE_STUMP_MAX_VOLUME_FRACTION)
        # the mirror of a mandible missing one part is mostly that part: only the mesh itself is checked
        if frac > limit and not (region.kind == "one_stump" and k > 0):
            key = "defect.box" if defect.box is not None else "defect.planes"
            raise ConfigError(f"{key}: the region holds {100 * frac:.0f} % of the "
                              f"{'mandible' if k == 0 else 'mirror model'}'s volume (more than "
                              f"{limit:g}, defect.max_volume_fraction = {defect.max_volume_fraction}); the "
                              "planes or box cut (almost) everything: check them")
    region.info["volume_mm3"] = region.volume
    if plane is not None:
        region.position = classify_position(region, plane)
        region.side = {1: "left", 2: "right", 3: "midline"}[region.position]
        if defect.side is not None and defect.side != region.side:
            raise ConfigError(f"defect.side = '{defect.side}', but the region lies "
                              f"{'across the midline' if region.side == 'midline' else 'on the ' + region.side}"
                              f" (Position {region.position}) of the mid-sagittal plane; fix defect.side or "
                              "the planes")
    return region


def symphysis_point(mesh: trimesh.Trimesh, plane: Optional[dict] = None) -> np.ndarray:
    """The most anterior point of the mandible (LPS: smallest y; with a mid-sagittal plane, the most
    anterior point within 10 mm of it), LPS mm: where the arch crosses the midline."""
    v = np.asarray(mesh.vertices, float)
    ap = np.array([0.0, 1.0, 0.0])
    if plane is not None:
        n = unit(plane["normal"])
        ap = unit(ap - (ap @ n) * n)
        near = np.abs((v - np.asarray(plane["point"], float)) @ n) < 10.0
        if near.sum() >= 10:
            v = v[near]
    return v[int(np.argmin(v @ ap))]


def _one_stump_region(mesh, defect, plane, extra) -> DefectRegion:
    """One resection plane and the side: everything beyond the cut (away from the symphysis) on that
    side of the mid-sagittal plane (before the plane is known: of the sagittal LPS plane through the
    symphysis), within the bounds of the meshes grown by the largest mandible half-width."""
    import manifold3d as m3

    (rp,) = defect.planes
    p = np.asarray(rp.point, float)
    n = unit(rp.normal)
    sym = symphysis_point(mesh, plane)
    if (sym - p) @ n > 0:          # the defect lies away from the symphysis
        n = -n
    if abs((sym - p) @ n) < 5.0:
        raise ConfigError(f"defect.planes[0] (point {np.round(p, 1).tolist()}) passes within 5 mm of the "
                          f"symphysis {np.round(sym, 1).tolist()}: a one-stump defect is cut behind it; a defect "
                          "across the midline needs two planes")
    sign = 1.0 if defect.side == "left" else -1.0
    if plane is not None:
        m = unit(plane["normal"])
        m = m if m[0] >= 0 else -m
        q = np.asarray(plane["point"], float)
    else:
        m, q = np.array([1.0, 0.0, 0.0]), sym
    m = sign * m
    if (p - q) @ m < 0:
        raise ConfigError(f"defect.side = '{defect.side}', but the resection point {np.round(p, 1).tolist()} lies "
                          f"on the other side of the {'mid-sagittal plane' if plane else 'symphysis'}: fix "
                          "defect.side or the point")
    # the missing half is not in the mesh: its mirror image across the side plane bounds it
    corners = np.array(np.meshgrid(*mesh.bounds.T)).reshape(3, -1).T
    mirrored = corners - 2 * ((corners - q) @ m)[:, None] * m
    pts = np.vstack([corners, mirrored, *[e.bounds for e in extra]])
    lo = pts.min(axis=0) - tol.DEFECT_ONE_STUMP_PAD_MM
    hi = pts.max(axis=0) + tol.DEFECT_ONE_STUMP_PAD_MM
    core = m3.Manifold.cube((hi - lo).tolist()).translate(lo.tolist())
    sec = stump_section(mesh, p, n, 0, defect, what="defect.planes", one_stump=True)
    man = core.trim_by_plane(m.tolist(), float(m @ q)).trim_by_plane(n.tolist(), float(n @ p))
    check_manifold(man, "defect region (one stump)")
    return DefectRegion("one_stump", man, sections=[sec], core=core, box=(lo, hi), side_plane=(q, m),
                        info={"symphysis_mm": sym.tolist()})


def defect_region(mesh: trimesh.Trimesh, defect_settings, plane: Optional[dict] = None) -> DefectRegion:
    """The closed solid to rebuild, from two resection planes (or a box).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Mandible (intact, or with the defect already missing), LPS mm, a closed volume.
    defect_settings : config.DefectSettings
    plane : dict, optional
        Mid-sagittal plane (``point``, ``normal``); when given, the region is classified
        (Position 1 left, 2 right, 3 across the midline) and ``defect_settings.side`` is checked.

    Returns
    -------
    DefectRegion
        ``.manifold`` / ``.mesh`` the closed solid, ``.position``, ``.side``, ``.sections``.
    """
    return build_region(mesh, defect_settings, plane)


def mirror_margin(region: DefectRegion, plane: dict) -> tuple[int, float]:
    """Does the mirror image of healthy bone cover the cuts? (position, margin mm).

    Asks it of the stumps' cut faces, not of the region's envelope (which is grown beyond the
    bone): when both cross-sections lie on one side of the mid-sagittal plane, the bone between
    them along the arch does too, and its mirror image comes from healthy bone on the other side.
    ``margin`` is the clearance of the cut face nearest the plane (positive: covered, position 1
    left or 2 right); negative, how far the cuts reach across it (position 3, hole filling for
    what the mirror does not cover).
    """
    n = unit(plane["normal"])
    n = n if n[0] >= 0 else -n
    d = np.concatenate([(s.loop - np.asarray(plane["point"], float)) @ n for s in region.sections])
    left, right = float(d.min()), float(-d.max())
    if left > 0:
        return 1, left
    if right > 0:
        return 2, right
    return 3, max(left, right)


def classify_position(region, plane: dict, tolerance: float = tol.MIDLINE_TOLERANCE_MM) -> int:
    """Paper Fig. 3: 1 = left of the mid-sagittal plane, 2 = right, 3 = across it.

    ``region`` is a :class:`DefectRegion` or a trimesh; left is +x (LPS) side of the plane.
    Two resection planes: by :func:`mirror_margin` (the cut faces); a box or a mesh: by its vertices.
    """
    if isinstance(region, DefectRegion) and region.kind == "planes":
        return mirror_margin(region, plane)[0]
    if isinstance(region, DefectRegion) and region.kind == "one_stump":
        n = unit(plane["normal"])
        return 1 if region.side_plane[1] @ (n if n[0] >= 0 else -n) > 0 else 2
    verts = region.mesh.vertices if isinstance(region, DefectRegion) else np.asarray(region.vertices)
    n = unit(plane["normal"])
    if n[0] < 0:
        n = -n
    d = (verts - np.asarray(plane["point"], float)) @ n
    if d.min() < -tolerance and d.max() > tolerance:
        return 3
    return 1 if d.mean() > 0 else 2
