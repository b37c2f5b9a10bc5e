"""Mesh quality checks and atomic writers for meshes and JSON reports.

:func:`mesh_qa` measures a triangle mesh (closedness, orientation, manifoldness, shells, genus,
volume, area, bounds) into a JSON-ready dict; :func:`require_qa` raises :class:`QAError` naming
the stage and what failed. :func:`write_mesh` and :func:`write_json` write to a temporary file
in the target folder and rename it, so a crash never leaves a half-written output.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import QAError


def _vertex_manifold(faces: np.ndarray, nv: int) -> bool:
    """True when the faces around every vertex form a single fan (one disc or half-disc).

    General form, for any mesh (open, non-manifold): :func:`mesh_qa_arrays` uses the cheaper
    corner-cycle count of closed oriented meshes and calls this only for the others.
    """
    faces = np.asarray(faces)
    if len(faces) == 0:
        return True
    # Faces around each vertex, and edges between consecutive faces of that vertex: for every
    # face corner (v, a, b) the face links the wedge edges (v, a) and (v, b); the wedges of a
    # manifold vertex form one connected chain (union-find over wedge edges per vertex).
    corners = np.concatenate([faces[:, [0, 1, 2]], faces[:, [1, 2, 0]], faces[:, [2, 0, 1]]])
    v, a, b = corners[:, 0], corners[:, 1], corners[:, 2]
    ea = v.astype(np.int64) * nv + a
    eb = v.astype(np.int64) * nv + b
    keys, inv = np.unique(np.concatenate([ea, eb]), return_inverse=True)
    n = keys.size
    ia, ib = inv[:len(ea)], inv[len(ea):]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(ia), np.int8), (ia, ib)), shape=(n, n))
    _, roots = connected_components(graph, directed=False)
    owner = keys // nv
    # Number of distinct wedge chains per vertex must be 1 (pairs encoded as one int64 key:
    # 1-D unique is an order of magnitude faster than row-unique on millions of corners).
    pair_keys = np.unique(owner.astype(np.int64) * (int(roots.max()) + 1) + roots)
    counts = np.bincount(pair_keys // (int(roots.max()) + 1), minlength=nv)
    used = np.bincount(faces.ravel(), minlength=nv) > 0
    return bool(np.all(counts[used] == 1))


def _one_fan_per_vertex(nxt: np.ndarray, corner_vertex: np.ndarray, nv: int, max_steps: int = 10_000) -> bool:
    """Whether the corner permutation ``nxt`` ("next face around the vertex" of a closed oriented
    mesh) has one cycle per used vertex: the cycle from each vertex's first corner, walked for all
    vertices at once, must be as long as the vertex has corners. As many steps as the highest
    valence (~50 on a fine lattice; 3-5x faster than scipy's components of 20 M corners); beyond
    ``max_steps`` (a pathological fan) the cycles are counted as graph components instead."""
    count = np.bincount(corner_vertex, minlength=nv)
    first = first_use(corner_vertex, nv)
    idx = np.flatnonzero(count)
    start = first[idx]
    cur, steps = nxt[start], 1
    while len(idx) and steps <= max_steps:
        back = cur == start
        if np.any(count[idx[back]] != steps):
            return False                    # a cycle shorter than the vertex's corners: two fans
        keep = ~back
        idx, start, cur = idx[keep], start[keep], nxt[cur[keep]]
        steps += 1
    if len(idx):
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import connected_components

        cyc = csr_matrix((np.ones(len(nxt), np.int8), nxt, np.arange(len(nxt) + 1)), shape=(len(nxt), len(nxt)))
        n_cycles, _ = connected_components(cyc, directed=True, connection="strong")
        return n_cycles == int(np.count_nonzero(count))
    return True


def _face_areas_normals(vertices: np.ndarray, faces: np.ndarray, chunk: int = 1_000_000):
    """Per-face area (mm^2) and unit normal (float64; zero for degenerate faces), in chunks."""
    area = np.empty(len(faces))
    normal = np.empty((len(faces), 3))
    for s in range(0, len(faces), chunk):
        f = faces[s:s + chunk]
        _corner_areas_normals(*(vertices[f[:, i]] for i in range(3)), area[s:s + len(f)], normal[s:s + len(f)])
    return area, normal


def _corner_areas_normals(v0, v1, v2, areas=None, normals=None) -> None:
    """Fill ``areas`` (mm^2) and unit ``normals`` (0 for degenerate faces) of the triangles with
    corners ``v0, v1, v2`` (n, 3): the one expression behind every area and STL normal here."""
    c = np.cross(v1 - v0, v2 - v0)
    n2 = np.sqrt(np.einsum("ij,ij->i", c, c))
    if areas is not None:
        areas[...] = 0.5 * n2
    if normals is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            normals[...] = np.where(n2[:, None] > 0, c / n2[:, None], 0.0)


def first_use(index: np.ndarray, n: int) -> np.ndarray:
    """For each of ``n`` items, the first position in ``index`` naming it (``len(index)`` if none):
    e.g. each vertex's first corner in ``faces.ravel()``."""
    first = np.full(n, len(index), np.int64)
    np.minimum.at(first, index, np.arange(len(index), dtype=np.int64))
    return first


def manifold_refusals() -> tuple:
    """The exceptions manifold3d's constructor raises for a mesh it refuses, for an ``except`` clause:
    ``ManifoldError`` from 4.0 on; none up to 3.x, which reports the refusal in ``status()``."""
    import manifold3d

    err = getattr(manifold3d, "ManifoldError", None)
    return (err,) if err is not None else ()


def vertex_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of a triangle mesh's vertices (two vertices are connected when a face
    holds both): ``(n, labels (n_vertices,))`` by ``scipy.sparse.csgraph.connected_components``
    (numbered by each component's smallest vertex; a vertex in no face is its own). scipy.sparse is
    imported here, not with the module, so a process that never counts shells does not pay for it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(faces, np.int64).reshape(-1, 3)
    n = int(n_vertices)
    a, b, c = F[:, 0], F[:, 1], F[:, 2]
    g = coo_matrix((np.ones(2 * len(F), np.int8), (np.concatenate([a, b]), np.concatenate([b, c]))), shape=(n, n))
    k, labels = connected_components(g.tocsr(), directed=True, connection="weak")
    return int(k), labels


def shells(man) -> list:
    """The closed surfaces of a manifold3d Manifold, each as its own Manifold: a solid's outer surface
    with positive volume, an internal cavity's with negative volume.

    manifold3d up to 3.x returned this from ``decompose()``; 4.0 keeps a cavity with the solid around
    it (a cube with a void decomposes into one part), and the cavity removal of the prosthesis, the
    repair's largest-shell rule and the lattice's shell counts need them apart. Triangles sharing a
    vertex belong to one surface (manifold3d meshes share no vertex between surfaces).
    """
    import manifold3d

    mesh = man.to_mesh64()      # double precision: the pieces are used in further Booleans
    verts = np.asarray(mesh.vert_properties, np.float64)[:, :3]
    tris = np.asarray(mesh.tri_verts, np.int64)
    if len(tris) == 0:
        return []
    _, vlab = vertex_components(tris, len(verts))
    tri_label = vlab[tris[:, 0]]
    # numbered by first triangle, as a graph search over triangles-then-vertices numbers them
    _, first = np.unique(tri_label, return_index=True)
    ids = tri_label[np.sort(first)]
    if len(ids) == 1:
        return [man]
    out = []
    for i in ids:
        t = tris[tri_label == i]
        used, local = np.unique(t, return_inverse=True)
        out.append(manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.ascontiguousarray(verts[used]),
                                                         tri_verts=local.reshape(-1, 3).astype(np.uint64))))
    return out


def self_intersecting_faces(vertices: np.ndarray, faces: np.ndarray,
                            depth: float = tol.SELF_INTERSECTION_DEPTH_MM) -> np.ndarray:
    """(m,) bool: the faces that cross another face of the mesh by more than ``depth`` (mm).

    A closed, consistently oriented surface can still cross itself (a fold): ``is_volume`` does
    not see it, manifold3d 3.x builds a Manifold from it, and a Boolean or a print carries it.
    pymeshlab's face-face test picks the candidates; it also flags rounding (coplanar triangles
    of a flat face, slivers touching within float precision), so each candidate pair is confirmed
    by :func:`_crossing_pairs` at ``depth``."""
    import pymeshlab

    vertices = np.asarray(vertices, float)
    faces = np.asarray(faces, np.int64)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertices, faces.astype(np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    cand = np.flatnonzero(ms.current_mesh().face_selection_array())
    out = np.zeros(len(faces), bool)
    if len(cand) < 2:
        return out
    tri = vertices[faces[cand]]
    lo, hi = tri.min(axis=1) - depth, tri.max(axis=1) + depth
    # pairs of candidates whose boxes overlap (an R-tree: a few large flat faces among the
    # candidates do not make every pair a neighbour)
    from rtree import index

    prop = index.Property(dimension=3)
    tree = index.Index(((k, (*lo[k], *hi[k]), None) for k in range(len(cand))), properties=prop)
    hits = [(k, m) for k in range(len(cand)) for m in tree.intersection((*lo[k], *hi[k])) if m > k]
    if not hits:
        return out
    i, j = np.asarray(hits, np.int64).T
    hit = _crossing_pairs(tri[i], tri[j], depth)
    out[cand[i[hit]]] = True
    out[cand[j[hit]]] = True
    return out


def _crossing_pairs(A: np.ndarray, B: np.ndarray, depth: float) -> np.ndarray:
    """(k,) bool for triangle pairs A, B (k, 3, 3): each triangle reaches more than ``depth`` to
    both sides of the other's plane and their segments on the two planes' common line overlap by
    more than ``depth`` (the interval test of Möller's triangle-triangle intersection, with a
    margin instead of exact signs; a shared vertex or edge is not a crossing)."""
    def plane(T):
        n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0), ln[:, 0] > 0

    nA, okA = plane(A)
    nB, okB = plane(B)
    dB = np.einsum("kij,kj->ki", B - A[:, :1], nA)   # B's corners off A's plane
    dA = np.einsum("kij,kj->ki", A - B[:, :1], nB)
    straddle = (dA.max(1) > depth) & (dA.min(1) < -depth) & (dB.max(1) > depth) & (dB.min(1) < -depth)
    line = np.cross(nA, nB)
    ll = np.linalg.norm(line, axis=1, keepdims=True)
    ok = straddle & okA & okB & (ll[:, 0] > 1e-9)
    line = np.divide(line, ll, out=np.zeros_like(line), where=ll > 0)

    def interval(T, d):
        lo = np.full(len(T), np.inf)
        hi = np.full(len(T), -np.inf)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            da, db = d[:, a], d[:, b]
            cross = (da * db) <= 0
            w = np.divide(da, da - db, out=np.zeros_like(da), where=(da - db) != 0)
            p = T[:, a] + w[:, None] * (T[:, b] - T[:, a])
            t = np.einsum("kj,kj->k", p, line)
            lo = np.where(cross, np.minimum(lo, t), lo)
            hi = np.where(cross, np.maximum(hi, t), hi)
        return lo, hi

    loA, hiA = interval(A, dA)
    loB, hiB = interval(B, dB)
    return ok & ((np.minimum(hiA, hiB) - np.maximum(loA, loB)) > depth)


def signed_volume(vertices: np.ndarray, faces: np.ndarray, chunk: int = 2_000_000) -> float:
    """Signed volume (mm^3) of a closed triangle mesh (divergence theorem), relative to its vertex
    centroid; ``faces`` in chunks so a scaffold of millions of triangles needs no full copy."""
    return _volume_areas_normals(vertices, faces, chunk)


def _volume_areas_normals(vertices: np.ndarray, faces: np.ndarray, chunk: int = 2_000_000,
                          areas: np.ndarray | None = None, normals: np.ndarray | None = None) -> float:
    """:func:`signed_volume`, filling ``areas`` (F,) with the face areas (mm^2) and ``normals``
    (F, 3) with the unit face normals (0 for degenerate faces) from the same corner gathers, when
    given: the mesh QA needs the areas and the STL writer the normals (:func:`write_mesh`), and
    gathering a fine scaffold's 20 M corners costs seconds each time. Areas and normals are those
    of :func:`_face_areas_normals` to the bit."""
    c = vertices.mean(axis=0) if len(vertices) else np.zeros(3)
    total = 0.0
    for s in range(0, len(faces), chunk):
        f = faces[s:s + chunk]
        v0, v1, v2 = (vertices[f[:, i]] for i in range(3))
        a, b, d = v0 - c, v1 - c, v2 - c
        total += float(np.einsum("ij,ij->", a, np.cross(b, d))) / 6.0
        if areas is None and normals is None:
            continue
        del a, b, d
        _corner_areas_normals(v0, v1, v2, None if areas is None else areas[s:s + len(f)],
                              None if normals is None else normals[s:s + len(f)])
    return total


def mesh_qa_arrays(vertices: np.ndarray, faces: np.ndarray, *,
                   manifold3d_max_faces: int | None = None, face_normals_out: np.ndarray | None = None) -> dict:
    """:func:`mesh_qa` of a mesh given as arrays: ``vertices`` (V, 3) mm, ``faces`` (F, 3) int.

    Everything is computed from one sort of the F*3 undirected edge keys, so no trimesh caches
    (face adjacency, edge tables) are built: edge counts give ``watertight`` and
    ``edge_manifold``, the direction bits of each edge pair ``winding_consistent``, consecutive
    faces of an edge the shells. On closed, oriented meshes the fans are counted as cycles of the
    corner permutation "next face around the vertex" (one cycle per used vertex), else by the
    general wedge union of :func:`_vertex_manifold`. The same figures as trimesh's properties.

    manifold3d's own check (the ``Manifold`` constructor costs ~2 µs per triangle) runs on meshes
    up to ``manifold3d_max_faces`` triangles (default ``tolerances.QA_MANIFOLD3D_MAX_FACES``);
    above it ``manifold3d_status`` is ``"skipped"`` and ``manifold`` rests on the equivalent edge
    pairing and vertex-fan checks (what manifold3d's NotManifold test checks).

    ``face_normals_out``: an (F, 3) array to fill with the unit face normals on the way (for
    :func:`write_mesh`, which would otherwise compute them again).

    Steps: :func:`_edge_table`, :func:`_face_shells`, :func:`_fans_of_closed_mesh` (or
    :func:`_vertex_manifold`), :func:`_shell_euler`, :func:`_manifold3d_status`.
    """
    from mandible_scaffold import tolerances as tol

    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nf, nv_all = len(F), max(len(V), 1)
    limit = tol.QA_MANIFOLD3D_MAX_FACES if manifold3d_max_faces is None else manifold3d_max_faces
    if nf == 0:
        return {"watertight": False, "winding_consistent": False, "is_volume": False, "edge_manifold": False,
                "vertex_manifold": False, "manifold3d_status": "empty", "manifold": False, "shells": 0,
                "genus": [], "euler": [], "volume_mm3": None, "area_mm2": 0.0,
                "bbox_min_mm": [0.0] * 3, "bbox_max_mm": [0.0] * 3, "extent_mm": [0.0] * 3,
                "n_vertices": int(len(V)), "n_faces": 0, "degenerate_faces": 0}
    a, order, starts, counts, up, fa, fb = _edge_table(F, nv_all)
    n_edges = len(starts)
    edge_manifold = bool(np.all(counts == 2))
    watertight = edge_manifold          # trimesh: every edge in exactly two faces
    # every edge of two faces runs once each way; with more or fewer faces it cannot
    s2 = starts[counts == 2]
    winding = bool(np.all(up[s2] != up[s2 + 1]))
    del up, s2
    n_shells, labels = _face_shells(fa, fb, nf)
    del fa, fb
    vertex_used = np.zeros(nv_all, bool)
    vertex_used[a] = True
    if watertight and winding:
        vertex_manifold = _fans_of_closed_mesh(order, a, nf, nv_all)
    else:
        vertex_manifold = _vertex_manifold(F, nv_all)
    euler = _shell_euler(labels, n_shells, a, order, starts, vertex_used, vertex_manifold, nv_all)
    genus = [(2 - chi) // 2 if chi % 2 == 0 else None for chi in euler]
    del order, a

    status = _manifold3d_status(V, F) if nf <= limit else "skipped"
    area = np.empty(nf)
    volume = _volume_areas_normals(V, F, areas=area, normals=face_normals_out)
    if not watertight:
        volume = None
    used_v = V[vertex_used[:len(V)]]
    lo, hi = used_v.min(axis=0), used_v.max(axis=0)
    finite = bool(np.isfinite(V).all())
    is_volume = bool(watertight and winding and finite and volume is not None and volume > 0)
    return {
        "watertight": watertight,
        "winding_consistent": winding,
        "is_volume": is_volume,
        "edge_manifold": edge_manifold,
        "vertex_manifold": bool(vertex_manifold),
        "manifold3d_status": status,
        "manifold": bool(edge_manifold and vertex_manifold and status in ("NoError", "skipped")),
        "shells": int(n_shells),
        "genus": genus,
        "euler": euler,
        "volume_mm3": volume,
        "area_mm2": float(area.sum()),
        "bbox_min_mm": [float(v) for v in lo],
        "bbox_max_mm": [float(v) for v in hi],
        "extent_mm": [float(v) for v in hi - lo],
        "n_vertices": int(len(V)),
        "n_faces": int(nf),
        "n_edges": int(n_edges),
        "degenerate_faces": int(np.count_nonzero(area <= 1e-12)),
    }


def _edge_table(F: np.ndarray, nv_all: int):
    """The F*3 face corners sorted by undirected edge key. Corner i is (face i // 3, slot i % 3),
    directed edge a[i] -> b[i].

    Returns ``a`` (3F,) the corners' start vertices, ``order`` (3F,) the corners in key order,
    ``starts``/``counts`` (E,) each edge's first position in that order and its number of
    corners, ``up`` (3F,) the direction bit of each corner's edge in key order, and ``fa``,
    ``fb`` the face pairs joined through an edge (consecutive corners of one key). The keys
    themselves are dropped here, before the caller builds the face graph: on a scaffold of
    millions of triangles they are the largest array."""
    a = F.ravel()
    b = F[:, [1, 2, 0]].ravel()
    ukey = np.minimum(a, b) * nv_all + np.maximum(a, b)
    # any order within an edge's corners will do: every use below is symmetric in the pair
    order = np.argsort(ukey)
    us = ukey[order]
    # a closed edge-manifold mesh (the usual case) is keys in equal pairs, each pair distinct
    # from the next: checked without building the run starts and lengths of 3F corners
    if len(us) % 2 == 0 and np.array_equal(us[0::2], us[1::2]) and bool(np.all(us[2::2] != us[1:-1:2])):
        starts = np.arange(0, len(us), 2)
        counts = np.full(len(starts), 2, np.int64)
    else:
        starts = np.flatnonzero(np.concatenate([[True], us[1:] != us[:-1]]))
        counts = np.diff(np.append(starts, len(us)))
    up = (a > b)[order]                 # direction bit of each corner's edge, in key order
    # shells: faces joined through every edge they share (consecutive corners in key order)
    same = us[1:] == us[:-1]
    del us, ukey, b
    fa, fb = order[:-1][same] // 3, order[1:][same] // 3
    return a, order, starts, counts, up, fa, fb


def _face_shells(fa: np.ndarray, fb: np.ndarray, nf: int) -> tuple[int, np.ndarray]:
    """Shells: the number of connected face sets, and each face's shell (F,), faces joined
    through the pairs ``fa``-``fb``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(fa), np.int8), (fa, fb)), shape=(nf, nf)).tocsr()
    return connected_components(graph, directed=True, connection="weak")


def _fans_of_closed_mesh(order: np.ndarray, a: np.ndarray, nf: int, nv_all: int) -> bool:
    """Vertex-manifold check of a closed, consistently wound mesh: one fan per used vertex."""
    # twin corner of each corner (the other direction of its edge) and the corner cycle
    # c -> twin(previous corner of c's face): the faces around c's vertex, in order; one
    # out-edge per corner, so the graph is a permutation given straight as CSR
    twin = np.empty(3 * nf, np.int64)
    twin[order[0::2]] = order[1::2]
    twin[order[1::2]] = order[0::2]
    nxt = twin[np.arange(3 * nf).reshape(-1, 3)[:, [2, 0, 1]].ravel()]
    del twin
    return _one_fan_per_vertex(nxt, a, nv_all)


def _shell_euler(labels: np.ndarray, n_shells: int, a: np.ndarray, order: np.ndarray, starts: np.ndarray,
                 vertex_used: np.ndarray, vertex_manifold: bool, nv_all: int) -> list[int]:
    """Euler characteristic V - E + F of each shell (``labels``: each face's shell)."""
    f_count = np.bincount(labels, minlength=n_shells)
    corner_label = np.repeat(labels, 3)
    if vertex_manifold:     # each vertex lies in one shell
        vertex_label = np.zeros(nv_all, np.int64)
        vertex_label[a] = corner_label
        v_count = np.bincount(vertex_label[vertex_used], minlength=n_shells)
    else:
        vert_label_keys = np.unique(corner_label.astype(np.int64) * nv_all + a)
        v_count = np.bincount(vert_label_keys // nv_all, minlength=n_shells)
    e_count = np.bincount(corner_label[order[starts]], minlength=n_shells)
    return [int(c) for c in (v_count - e_count + f_count)]


def _manifold3d_status(V: np.ndarray, F: np.ndarray) -> str:
    """manifold3d's verdict on the mesh: its status name ("NoError", "NotManifold", ...) or the
    error it raised."""
    import manifold3d

    try:
        man = manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(V, np.float32),
                                                  tri_verts=np.asarray(F, np.uint32)))
        # the enum member name: its str() changed across manifold3d releases
        # ("Error.NoError" up to 3.x, "No error" in 4.0)
        return man.status().name
    except Exception as exc:  # manifold3d refuses some inputs outright
        return f"error: {exc}"


def mesh_qa(mesh: trimesh.Trimesh) -> dict:
    """JSON-ready quality report of a triangle mesh (lengths in mm).

    Keys: ``watertight``, ``winding_consistent``, ``is_volume``, ``edge_manifold``,
    ``vertex_manifold``, ``manifold3d_status``, ``manifold``, ``shells``, ``genus`` (per shell,
    from the Euler characteristic V - E + F = 2 - 2g of each closed shell), ``euler``,
    ``volume_mm3``, ``area_mm2``, ``bbox_min_mm``, ``bbox_max_mm``, ``extent_mm``,
    ``n_vertices``, ``n_faces``, ``n_edges``, ``degenerate_faces``. Computed on the arrays
    (:func:`mesh_qa_arrays`).
    """
    return mesh_qa_arrays(mesh.vertices, mesh.faces)


def require_qa(mesh: trimesh.Trimesh, stage: str, max_shells: int | None = 1,
               face_normals_out: np.ndarray | None = None) -> dict:
    """:func:`mesh_qa`, raising :class:`QAError` naming ``stage`` when the mesh is not a closed,
    consistently oriented, manifold solid with positive volume and at most ``max_shells`` shells.
    ``face_normals_out``: see :func:`mesh_qa_arrays`."""
    qa = mesh_qa_arrays(mesh.vertices, mesh.faces, face_normals_out=face_normals_out)
    failed = []
    if qa["n_faces"] == 0:
        failed.append("the mesh has no faces")
    else:
        if not qa["watertight"]:
            failed.append("not watertight (open boundary or edges shared by more than two faces)")
        if not qa["winding_consistent"]:
            failed.append("face winding is inconsistent")
        if not qa["edge_manifold"]:
            failed.append("not edge-manifold")
        if not qa["vertex_manifold"]:
            failed.append("not vertex-manifold (a vertex joins separate fans)")
        if qa["manifold3d_status"] not in ("NoError", "skipped"):
            failed.append(f"manifold3d status {qa['manifold3d_status']}")
        if qa["volume_mm3"] is not None and qa["volume_mm3"] <= 0:
            failed.append(f"volume {qa['volume_mm3']:g} mm^3 is not positive (normals point inward)")
        if not qa["is_volume"] and not failed:
            failed.append("not a volume (non-finite vertices)")
        if max_shells is not None and qa["shells"] > max_shells:
            failed.append(f"{qa['shells']} shells, at most {max_shells} allowed")
    if failed:
        raise QAError(f"{stage}: mesh failed quality checks: " + "; ".join(failed)
                      + f" ({qa['n_faces']} faces, {qa['shells']} shells)")
    return qa


def _atomic_target(path: str | os.PathLike) -> tuple[Path, Path]:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    return path, Path(tmp)


def weld_float32(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct float32 positions of ``vertices`` and, per vertex, its row in them.

    Returns ``(unique (U, 3) float32, inverse (V,) int64)``; the unique rows come in the order of
    their first occurrence, so a mesh without coincidences keeps its vertex order. Keyed by a 64-bit
    hash of the three float32 bit patterns (-0.0 taken as 0.0) and verified bit for bit, so a hash
    collision can never merge two distinct positions: ~10x faster than a row-wise ``np.unique``.
    """
    v32 = np.array(vertices, dtype=np.float32, order="C", copy=True).reshape(-1, 3)
    v32 += np.float32(0.0)                       # -0.0 -> 0.0
    n = len(v32)
    if n == 0:
        return v32.reshape(0, 3), np.zeros(0, np.int64)
    bits = v32.view(np.uint32)
    col = lambda c: bits[:, c].astype(np.uint64)
    with np.errstate(over="ignore"):
        h = (col(0) * np.uint64(0x9E3779B97F4A7C15)) ^ (col(1) << np.uint64(21)) ^ (col(1) >> np.uint64(11))
        h = (h ^ (h >> np.uint64(31))) * np.uint64(0xBF58476D1CE4E5B9)
        h ^= col(2) * np.uint64(0x94D049BB133111EB)
        h = (h ^ (h >> np.uint64(29))) * np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
    order = np.argsort(h)
    hs = h[order]
    del h
    new_group = np.concatenate([[True], hs[1:] != hs[:-1]])
    del hs
    # within a hash group, rows must match bit for bit (else a hash collision: the slow exact path)
    inside = ~new_group[1:]
    collision = False
    for c in range(3):
        x = bits[order, c]
        collision |= bool(np.any(x[1:][inside] != x[:-1][inside]))
    del x, inside
    if collision:
        _, first, inverse = np.unique(v32, axis=0, return_index=True, return_inverse=True)
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(first))
        return v32[np.sort(first)], rank[inverse.reshape(-1)]
    starts = np.flatnonzero(new_group)
    first = np.minimum.reduceat(order, starts)           # first occurrence of each position
    group = np.empty(n, np.int64)
    group[order] = np.cumsum(new_group) - 1
    by_first = np.argsort(first)
    rank = np.empty(len(first), np.int64)
    rank[by_first] = np.arange(len(first))
    return v32[first[by_first]], rank[group]


def separate_float32_coincident(vertices: np.ndarray, faces: np.ndarray,
                                step: float = tol.BOOLEAN_SIMPLIFY_MM) -> tuple[np.ndarray, int]:
    """Vertices (V, 3) with those that share a float32 position moved apart; returns (vertices,
    number of moves). ``vertices`` itself when none do.

    A closed float64 mesh can hold distinct vertices nanometres apart, or at one position where two
    sheets of its surface touch (a manifold3d Boolean where a cut grazes the surface). A binary STL
    welds them (:func:`snap_to_stl_precision`) and two edges then share four faces. All but the first
    vertex of each group move by ``step`` mm towards the centroid of their own faces (into their own
    sheet), so the STL keeps them apart; far below any print resolution. A cluster of tiny faces
    (five vertices within 1e-6 mm, a Boolean's sliver) can send two members towards one centroid,
    to one float32 position again: the moves repeat, for the vertices still shared only, up to
    ``tol.FLOAT32_SEPARATION_ROUNDS`` times."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    out, total = V, 0
    for _ in range(tol.FLOAT32_SEPARATION_ROUNDS):
        uniq, inverse = weld_float32(out)
        if len(uniq) == len(out):
            break
        _, first = np.unique(inverse, return_index=True)
        move = np.bincount(inverse)[inverse] > 1
        move[first] = False
        Fm = F[move[F].any(axis=1)]
        toward = np.zeros((len(out), 3))
        for k in range(3):
            np.add.at(toward, Fm[:, k], 0.5 * (out[Fm[:, (k + 1) % 3]] + out[Fm[:, (k + 2) % 3]]) - out[Fm[:, k]])
        idx = np.flatnonzero(move)
        d = toward[idx]
        norm = np.linalg.norm(d, axis=1)
        ok = norm > 0
        if not ok.any():
            break
        out = out.copy()
        out[idx[ok]] += step * d[ok] / norm[ok, None]
        total += int(ok.sum())
    return (vertices, 0) if total == 0 else (out, total)


def snap_to_stl_precision(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh as a binary STL will hold it: vertices rounded to float32 and welded.

    Distinct float64 vertices closer than float32 resolution become one, and a sliver face
    whose corners then coincide is dropped. Checking this mesh (not the float64 one) means the
    QA written next to an STL is true of the STL (its volume to the last bit). Returns ``mesh``
    itself when nothing changes.
    """
    import trimesh      # imported where used: a process reading STLs as arrays needs none of it

    uniq, inverse = weld_float32(mesh.vertices)
    if len(uniq) == len(mesh.vertices):
        V = np.asarray(mesh.vertices)
        V32 = uniq[inverse].astype(np.float64)
        if np.array_equal(V32, V):
            return mesh
        return trimesh.Trimesh(V32, np.asarray(mesh.faces), process=False)
    faces = inverse[np.asarray(mesh.faces)]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[keep]
    used = np.zeros(len(uniq), bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    snapped = trimesh.Trimesh(uniq[used].astype(np.float64), remap[faces], process=False)
    snapped.metadata["snapped_to_float32"] = {"vertices_welded": int(len(mesh.vertices) - len(uniq)),
                                             "faces_dropped": int((~keep).sum())}
    return snapped


#: numpy layout of one binary STL triangle record (50 bytes).
STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])


def stl_records(vertices: np.ndarray, faces: np.ndarray, start: int = 0, stop: int | None = None,
                normals: np.ndarray | None = None) -> np.ndarray:
    """Binary STL records of ``faces[start:stop]``: unit normals (from float64, or ``normals``, the
    whole mesh's, as :func:`_face_areas_normals` gives them) and float32 corners."""
    V = np.asarray(vertices)
    f = np.asarray(faces)[start:stop]
    rec = np.zeros(len(f), STL_RECORD)
    if normals is None:
        _, normal = _face_areas_normals(np.asarray(V, np.float64), f)
    else:
        normal = normals[start:start + len(f)]
    rec["normal"] = normal
    rec["vertices"] = V[f]
    return rec


def write_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike, header: bytes = b"",
               chunk: int = 1_000_000, face_normals: np.ndarray | None = None) -> str:
    """Write ``mesh`` as binary STL (millimetres, LPS), atomically; returns the file's SHA-256.

    Streamed in chunks of ``chunk`` triangles straight from the arrays (no whole-file bytes
    object). ``header``: up to 80 bytes (zero padded; must not start with ``solid``).
    ``face_normals``: the unit normals of this mesh's faces as the QA computed them
    (``face_normals_out`` of :func:`require_qa`; the same values), else computed here.
    """
    if face_normals is not None and len(face_normals) != len(mesh.faces):
        raise ValueError(f"write_mesh: {len(face_normals)} normals for {len(mesh.faces)} faces")
    import hashlib

    if len(header) > 80 or header[:5].lower() == b"solid":
        raise ValueError("STL header: at most 80 bytes, not starting with 'solid'")
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    path, tmp = _atomic_target(path)
    digest = hashlib.sha256()
    try:
        with open(tmp, "wb") as fh:
            head = header.ljust(80, b"\0") + np.uint32(len(F)).tobytes()
            fh.write(head)
            digest.update(head)
            for s in range(0, len(F), chunk):
                data = stl_records(V, F, s, s + chunk, normals=face_normals).tobytes()
                fh.write(data)
                digest.update(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return digest.hexdigest()


def read_stl_arrays(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, bytes]:
    """A binary STL as an indexed mesh: ``(vertices (U, 3) float32, faces (F, 3) int64, raw bytes)``.

    Corners with bit-identical coordinates become one vertex (:func:`weld_float32`), which is
    how the files written by :func:`write_mesh` from a welded mesh read back exactly.
    """
    from mandible_scaffold.errors import InputError

    raw = Path(path).read_bytes()
    if len(raw) < 84:
        raise InputError(f"{path}: {len(raw)} bytes, too short for a binary STL (84-byte header and count)")
    count = int(np.frombuffer(raw, "<u4", 1, 80)[0])
    if len(raw) != 84 + 50 * count:
        raise InputError(f"{path}: not a binary STL ({len(raw)} bytes for {count} triangles, expected "
                         f"{84 + 50 * count}); write it again with the stage that made it")
    rec = np.frombuffer(raw, STL_RECORD, count, 84)
    uniq, inverse = weld_float32(rec["vertices"].reshape(-1, 3))
    return uniq, inverse.reshape(-1, 3), raw


def read_stl_solid(path: str | os.PathLike, stage: str) -> tuple[np.ndarray, np.ndarray]:
    """A stage's input mesh as ``(vertices (n, 3) float64, faces (m, 3) int64)``: a binary STL by
    :func:`read_stl_arrays` (bit-identical corners welded in order of first use, which for the
    float32 STLs the stages write are the arrays ``trimesh.load(path, process=True)`` gives, without
    importing trimesh), any other file by trimesh."""
    from mandible_scaffold.errors import InputError

    try:
        v, f, _ = read_stl_arrays(path)
    except InputError:
        import trimesh

        mesh = trimesh.load(path, force="mesh", process=True)
        if not isinstance(mesh, trimesh.Trimesh):
            raise InputError(f"{path}: no triangle mesh in the file ({stage} input)") from None
        v, f = mesh.vertices, mesh.faces
    if len(f) == 0:
        raise InputError(f"{path}: no triangle mesh in the file ({stage} input)")
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def read_stl_welded(path: str | os.PathLike, arrays: str | os.PathLike | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_stl_arrays` without the bytes, remembered per file (path, size, mtime) for the
    process: the report's figures and its 3-D view read the same stage STLs (welding a fine
    scaffold's 20 M corners takes seconds).

    ``arrays``: the stage's indexed copy of the same mesh (:func:`write_mesh_arrays`); read instead
    of welding when it describes this STL (same byte size and triangle count), else the STL is
    welded as usual.
    """
    st = os.stat(path)
    if arrays is not None and os.path.isfile(arrays):
        sa = os.stat(arrays)
        got = _read_arrays_for(os.path.abspath(arrays), sa.st_size, sa.st_mtime_ns, st.st_size)
        if got is not None:
            return got
    return _read_stl_welded(os.path.abspath(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _read_stl_welded(path: str, size: int, mtime_ns: int) -> tuple[np.ndarray, np.ndarray]:
    v, f, _ = read_stl_arrays(path)
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


@functools.lru_cache(maxsize=8)
def _read_arrays_for(path: str, size: int, mtime_ns: int, stl_bytes: int):
    from mandible_scaffold.errors import InputError

    try:
        v, f, info = read_mesh_arrays(path)
    except InputError as exc:
        import logging

        # the figures and the view stay right (the STL is welded): a slower report, nothing to act on
        logging.getLogger(__name__).info("%s; welding the STL instead", exc)
        return None
    if info["stl_bytes"] != stl_bytes or 84 + 50 * len(f) != stl_bytes:
        return None
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


#: Fixed zip entry time of the ``.npz`` files written here: the same arrays give the same bytes.
NPZ_TIME = (1980, 1, 1, 0, 0, 0)


def write_npz(path: str | os.PathLike, arrays, compress: bool = True) -> None:
    """Write ``{name: array}`` as ``.npz`` (``np.load`` reads it), atomically and byte-reproducibly
    (fixed entry times and attributes; ``np.savez`` stamps the current time). ``compress``: deflate
    the entries (small files) or store them (large arrays that are read back often)."""
    import io
    import zipfile

    kind = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    path, tmp = _atomic_target(path)
    try:
        with zipfile.ZipFile(tmp, "w", kind) as z:
            for key, arr in arrays.items():
                zi = zipfile.ZipInfo(f"{key}.npy", date_time=NPZ_TIME)
                zi.compress_type, zi.create_system, zi.external_attr = kind, 3, 0o100644 << 16
                arr = np.ascontiguousarray(arr)
                if compress:
                    buf = io.BytesIO()
                    np.lib.format.write_array(buf, arr, allow_pickle=False)
                    z.writestr(zi, buf.getvalue())
                else:   # streamed: no second in-memory copy of a few hundred MB
                    with z.open(zi, "w", force_zip64=arr.nbytes > 2 ** 31 - 2 ** 26) as fh:
                        np.lib.format.write_array(fh, arr, allow_pickle=False)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def stl_read_order(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh with its vertices renumbered in the order of first use by the faces: the order in
    which :func:`read_stl_arrays` welds the STL :func:`write_mesh` writes of it (the triangle
    records, and so the STL bytes, do not change). The mesh itself when already in that order."""
    import trimesh

    F = np.asarray(mesh.faces, np.int64)
    nv = len(mesh.vertices)
    perm = np.argsort(first_use(F.ravel(), nv), kind="stable")
    if np.array_equal(perm, np.arange(nv)):
        return mesh
    rank = np.empty(nv, np.int64)
    rank[perm] = np.arange(nv)
    out = trimesh.Trimesh(np.asarray(mesh.vertices)[perm], rank[F], process=False)
    out.metadata.update(mesh.metadata)
    return out


def write_mesh_arrays(mesh: trimesh.Trimesh, path: str | os.PathLike, stl_sha256: str) -> None:
    """The indexed mesh of a stage STL (``vertices`` float32 (V, 3) mm LPS, ``faces`` uint32 (F, 3)),
    written beside it so the stages that read it need not weld its corners again (a fine
    scaffold: 3-4 s per reader). ``mesh``: as written to the STL (float32-exact, in
    :func:`stl_read_order`); the STL's SHA-256 and byte size are recorded with it."""
    V = np.asarray(mesh.vertices)
    V32 = V.astype(np.float32)
    if not np.array_equal(V32.astype(V.dtype), V):
        raise ValueError("write_mesh_arrays: vertices are not float32-exact (snap_to_stl_precision first)")
    F = np.asarray(mesh.faces)
    write_npz(path, {"vertices": V32, "faces": F.astype(np.uint32),
                     "stl_sha256": np.frombuffer(stl_sha256.encode(), np.uint8),
                     "stl_bytes": np.array([84 + 50 * len(F)], np.int64)}, compress=False)


def read_mesh_arrays(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(vertices (V, 3) float32, faces (F, 3) int64, {"stl_sha256", "stl_bytes"})`` of a file
    written by :func:`write_mesh_arrays`."""
    from mandible_scaffold.errors import InputError

    try:
        with np.load(path, allow_pickle=False) as z:
            v, f = z["vertices"], z["faces"].astype(np.int64)
            info = {"stl_sha256": bytes(z["stl_sha256"]).decode(), "stl_bytes": int(z["stl_bytes"].reshape(-1)[0])}
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"{path}: not a mesh arrays file written by a stage ({exc}); re-run the stage "
                         f"that made it") from None
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or (len(f) and f.max() >= len(v)):
        raise InputError(f"{path}: vertices {v.shape} / faces {f.shape} are not a triangle mesh; re-run the "
                         f"stage that made it")
    return v, f, info


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(obj, path: str | os.PathLike) -> None:
    """Write ``obj`` (numpy scalars and arrays allowed) as indented JSON, atomically."""
    path, tmp = _atomic_target(path)
    try:
        tmp.write_text(json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
