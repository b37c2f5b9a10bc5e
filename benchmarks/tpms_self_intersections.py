"""Self-intersections of a scaffold mesh: pymeshlab's flag, then an exact look at what it flags.

    python benchmarks/tpms_self_intersections.py MESH.npz      # arrays v, f (bench_tpms.py's ours.npz)

pymeshlab's ``compute_selection_by_self_intersections_per_face`` flags faces; of the flagged faces,
every pair within 3 mm (centroids) is then tested: pairs sharing no vertex for an edge crossing the
other triangle and pairs sharing one vertex for an edge crossing the other away from it (Moeller-
Trumbore, 1e-9 off the ends; the depth of the crossing edge's nearer end below the other plane),
coplanar pairs (normals within 1e-6, 1e-9 mm off the plane) for an overlap of their interiors
(2-D separating axes after shrinking both by 1e-7 of their size, so touching along an edge or at a
vertex is not overlap). Prints the counts (docs/tpms.md).
"""

from __future__ import annotations

import sys

import numpy as np


def _seg_tri(p, q, tri):
    e1, e2, d = tri[1] - tri[0], tri[2] - tri[0], q - p
    h = np.cross(d, e2)
    a = e1 @ h
    if abs(a) < 1e-30:
        return None
    s = p - tri[0]
    u = (s @ h) / a
    qv = np.cross(s, e1)
    v = (d @ qv) / a
    t = (e2 @ qv) / a
    return t if (0 <= u <= 1 and v >= 0 and u + v <= 1 and 1e-9 < t < 1 - 1e-9) else None


def _overlap_2d(A, B) -> bool:
    for P in (A, B):
        for k in range(3):
            e = P[(k + 1) % 3] - P[k]
            ax = np.array([-e[1], e[0]])
            pa, pb = A @ ax, B @ ax
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def main(path: str) -> None:
    import pymeshlab
    from scipy.spatial import cKDTree

    z = np.load(path)
    V, F = z["v"].astype(float), z["f"].astype(np.int64)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F))
    ms.compute_selection_by_self_intersections_per_face()
    sel = np.nonzero(ms.current_mesh().face_selection_array())[0]
    T, Fi = V[F[sel]], F[sel]
    n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    cen = T.mean(axis=1)
    tree = cKDTree(cen)
    crossings, coplanar, overlaps = [], 0, 0
    for i in range(len(T)):
        for j in tree.query_ball_point(cen[i], 3.0):
            if j <= i:
                continue
            shared = len(set(Fi[i].tolist()) & set(Fi[j].tolist()))
            if abs(n[i] @ n[j]) > 1 - 1e-6 and np.abs((T[j] - T[i][0]) @ n[i]).max() < 1e-9:
                coplanar += 1
                u = T[i][1] - T[i][0]
                u /= np.linalg.norm(u)
                w = np.cross(n[i], u)
                A, B = ((X - T[i][0]) @ np.stack([u, w], axis=1) for X in (T[i], T[j]))
                A, B = (X.mean(0) + (X - X.mean(0)) * (1 - 1e-7) for X in (A, B))
                overlaps += _overlap_2d(A, B)
            elif shared <= 1:
                for X, Y in ((T[i], T[j]), (T[j], T[i])):
                    for k in range(3):
                        p, q = X[k], X[(k + 1) % 3]
                        if _seg_tri(p, q, Y) is not None:
                            m = np.cross(Y[1] - Y[0], Y[2] - Y[0])
                            m /= np.linalg.norm(m)
                            crossings.append(min(abs((p - Y[0]) @ m), abs((q - Y[0]) @ m)))
    c = np.array(crossings)
    print(f"{len(F):,} triangles; pymeshlab flags {len(sel)}; among them {coplanar} coplanar pairs, {overlaps} "
          f"overlapping; {len(c)} edge crossings between pairs sharing at most a vertex"
          + (f", depth max {c.max():.3g} mm" if len(c) else ""))


if __name__ == "__main__":
    main(sys.argv[1])
