"""With a CT, one stump: the rebuilt condyle placed into its fossa (issue #28, item 1).

A plane (a rigid reflection) puts the rebuilt condyle at the mirror image of the intact one, and so
carries the patient's own asymmetry: on OpenKBP CTs with a half removed the reflection across the
intact mandible's plane left the condyle 4.3 mm (median) from the contour's. The fossa on the lost
side is the patient's real joint, found in the CT (:func:`repair.skull.match_fossa`,
``expected_condyle_mm``). After the mirror is placed and fitted to the stump, its ramus is bent so the
rebuilt condyle's centre goes there:

* a displacement field ``w(x) * offset``, ``offset`` = expected minus the mirror's condyle centre
  (:func:`repair.posture.condyle_centre`), a constant vector;
* ``w`` rises along the substitute from the cut to the condyle: with ``g_cut`` the distance along
  the surface (its edge graph) from the bone in front of the cut and ``g_head`` that from the
  condylar head, ``t = (g_cut - start) / ((g_cut - start) + g_head)`` (clipped to [0, 1]) and
  ``w = smoothstep(t)``: zero up to ``start`` mm from the cut (the seam and the section morph's fade
  do not move), one on the condylar head (moved whole, not reshaped), smooth in between;
* bounded (:func:`check_field`): an offset over ``SKULL_PLACE_MAX_OFFSET_MM`` or a field steeper than
  ``SKULL_PLACE_MAX_GRADIENT`` (mm of displacement per mm of surface, largest over the edges) is not
  applied. A displacement whose gradient stays below 1 is a one-to-one map: it cannot fold the
  surface; the bound keeps it well below, so the ramus is bent, not reshaped.

The caller (:func:`repair.model._place_condyle`) also runs the fold check (``unfold``, ``is_volume``)
on the bent mirror. Frame LPS, mm.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from mandible_scaffold import tolerances as tol


def _edge_graph(v: np.ndarray, faces: np.ndarray):
    """The mesh's edges as a symmetric sparse graph weighted by their lengths (mm), and the edges (m, 2)."""
    from scipy.sparse import coo_matrix

    e = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    e = np.unique(e, axis=0)
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    w = np.maximum(w, 1e-9)                   # csgraph drops zero weights (they would cut the graph)
    n = len(v)
    G = coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    return G, e


def surface_distance(G, sources: np.ndarray) -> np.ndarray:
    """Shortest path (mm) along the edge graph ``G`` from the nearest of ``sources`` (vertex indices);
    inf where no path reaches (another shell)."""
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(G, directed=False, indices=np.asarray(sources, int), min_only=True)


def condyle_field(v: np.ndarray, faces: np.ndarray, along: np.ndarray, head_centre, offset, start_mm: float,
                  head_radius_mm: float = tol.POSTURE_CONDYLE_HEAD_MM) -> tuple[Optional[np.ndarray], dict]:
    """The displacement (n, 3, mm) that moves the condylar head by ``offset`` (3,) and leaves the bone
    within ``start_mm`` (along the surface) of the cut where it is (see the module).

    Parameters
    ----------
    v, faces : the mirror's vertices (n, 3) LPS mm and faces (m, 3).
    along : (n,) signed distance (mm) of each vertex from the cut plane, positive into the defect.
    head_centre : (3,) the mirror's condyle centre; the head is the vertices within ``head_radius_mm``.
    offset : (3,) mm. start_mm : where the field starts rising, mm along the surface from the cut.

    Returns
    -------
    (disp or None, info): ``info`` holds ``start_mm`` and ``full_mm`` (the surface distance from the cut
    at which the field reaches the full offset: the condylar head's), ``max_gradient`` (largest
    |change of displacement| / edge length), ``moved_vertices``; None with ``reason`` when the field
    cannot be made (no bone in front of the cut, no head, a head not reached from the cut).
    """
    v = np.asarray(v, float)
    offset = np.asarray(offset, float)
    G, e = _edge_graph(v, np.asarray(faces))
    front = np.flatnonzero(np.asarray(along) <= 0)
    head = np.flatnonzero(np.linalg.norm(v - np.asarray(head_centre, float), axis=1) < head_radius_mm)
    info: dict = {"start_mm": float(start_mm)}
    if len(front) == 0 or len(head) == 0:
        info["reason"] = "the mirror has no bone in front of the cut" if len(front) == 0 else "no condylar head found"
        return None, info
    g_cut = surface_distance(G, front)
    g_head = surface_distance(G, head)
    reach = float(np.min(g_cut[head]))
    info["full_mm"] = reach
    if not np.isfinite(reach):
        info["reason"] = "the condylar head is not connected to the bone at the cut in the mirror"
        return None, info
    if reach - start_mm < tol.SKULL_PLACE_MIN_BEND_MM:
        info["reason"] = (f"the condyle is {reach:.0f} mm (along the surface) from the cut: too little ramus to bend "
                          f"beyond the seam's {start_mm:.0f} mm (at least {tol.SKULL_PLACE_MIN_BEND_MM:g} mm)")
        return None, info
    a = np.clip(g_cut - start_mm, 0.0, None)
    a[~np.isfinite(a)] = 0.0                   # not connected to the cut: not the substitute
    b = np.where(np.isfinite(g_head), g_head, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(a > 0, a / (a + b), 0.0)
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
    w = 3 * t ** 2 - 2 * t ** 3
    disp = w[:, None] * offset
    le = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    grad = np.linalg.norm(disp[e[:, 0]] - disp[e[:, 1]], axis=1) / np.maximum(le, 1e-9)
    info.update(max_gradient=float(grad.max()) if len(grad) else 0.0, moved_vertices=int((w > 1e-6).sum()))
    return disp, info


def check_field(offset_mm: float, max_gradient: float, max_offset_mm: float = tol.SKULL_PLACE_MAX_OFFSET_MM,
                max_grad: float = tol.SKULL_PLACE_MAX_GRADIENT) -> Optional[str]:
    """Why the field must not be applied (a sentence), or None: an offset over ``max_offset_mm`` (the
    fossa match or the plane is then more likely wrong than the ramus that much bent) or a field
    steeper than ``max_grad`` (the ramus reshaped, not bent)."""
    if offset_mm > max_offset_mm:
        return (f"the condyle would move {offset_mm:.1f} mm to reach the fossa (at most {max_offset_mm:g} mm, "
                "tolerances.SKULL_PLACE_MAX_OFFSET_MM): more than a bend of the mirrored ramus; the fossa match or "
                "the plane is more likely off")
    if max_gradient > max_grad:
        return (f"the bend would stretch the ramus by up to {max_gradient:.2f} mm per mm (at most {max_grad:g}, "
                "tolerances.SKULL_PLACE_MAX_GRADIENT): too little ramus between the seam and the condyle for this offset")
    return None
