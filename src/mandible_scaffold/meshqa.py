"""Mesh quality checks and atomic writers for meshes and JSON reports.

:func:`mesh_qa` measures a triangle mesh (closedness, orientation, manifoldness, shells, genus,
volume, area, bounds) into a JSON-ready dict; :func:`require_qa` raises :class:`QAError` naming
the stage and what failed. :func:`write_mesh` and :func:`write_json` write to a temporary file
in the target folder and rename it, so a crash never leaves a half-written output.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import QAError


def _vertex_manifold(mesh: trimesh.Trimesh) -> bool:
    """True when the faces around every vertex form a single fan (one disc or half-disc)."""
    faces = np.asarray(mesh.faces)
    nv = len(mesh.vertices)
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
    graph = coo_matrix((np.ones(len(ia), np.int8), (ia, ib)), shape=(n, n))
    _, roots = connected_components(graph, directed=False)
    owner = keys // nv
    # Number of distinct wedge chains per vertex must be 1 (pairs encoded as one int64 key:
    # 1-D unique is an order of magnitude faster than row-unique on millions of corners).
    pair_keys = np.unique(owner.astype(np.int64) * (int(roots.max()) + 1) + roots)
    counts = np.bincount(pair_keys // (int(roots.max()) + 1), minlength=nv)
    used = np.bincount(faces.ravel(), minlength=nv) > 0
    return bool(np.all(counts[used] == 1))


def mesh_qa(mesh: trimesh.Trimesh) -> dict:
    """JSON-ready quality report of a triangle mesh (lengths in mm).

    Keys: ``watertight``, ``winding_consistent``, ``is_volume``, ``edge_manifold``,
    ``vertex_manifold``, ``manifold3d_status``, ``manifold``, ``shells``, ``genus`` (per shell,
    from the Euler characteristic V - E + F = 2 - 2g of each closed shell), ``euler``,
    ``volume_mm3``, ``area_mm2``, ``bbox_min_mm``, ``bbox_max_mm``, ``extent_mm``,
    ``n_vertices``, ``n_faces``, ``degenerate_faces``.
    """
    import manifold3d

    faces = np.asarray(mesh.faces)
    nv_all = max(len(mesh.vertices), 1)
    # Undirected edges as int64 keys lo * nv + hi, one per face corner (face i owns rows i, i+F, i+2F).
    ends = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edge_keys = ends[:, 0].astype(np.int64) * nv_all + ends[:, 1]
    _, edge_count = np.unique(edge_keys, return_counts=True)
    edge_manifold = bool(len(edge_count) and np.all(edge_count == 2))
    vertex_manifold = _vertex_manifold(mesh) if len(faces) else False

    status = "empty"
    if len(faces):
        try:
            man = manifold3d.Manifold(manifold3d.Mesh(
                vert_properties=np.asarray(mesh.vertices, np.float32),
                tri_verts=np.asarray(faces, np.uint32)))
            status = str(man.status()).split(".")[-1]
        except Exception as exc:  # manifold3d refuses some inputs outright
            status = f"error: {exc}"

    labels = (trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(faces))
              if len(faces) else np.zeros(0, int))
    # Euler characteristic per shell, V - E + F, counted with one bincount each.
    n_shells = int(labels.max()) + 1 if len(faces) else 0
    corner_label = np.tile(labels, 3)
    f_count = np.bincount(labels, minlength=n_shells)
    vert_label_keys = np.unique(corner_label.astype(np.int64) * nv_all + faces.T.ravel()) if len(faces) else []
    v_count = np.bincount(np.asarray(vert_label_keys, np.int64) // nv_all, minlength=n_shells)
    edge_first = np.unique(edge_keys, return_index=True)[1] if len(faces) else []
    e_count = np.bincount(corner_label[edge_first], minlength=n_shells) if len(faces) else np.zeros(0, int)
    euler = [int(c) for c in (v_count - e_count + f_count)]
    genus = [(2 - chi) // 2 if chi % 2 == 0 else None for chi in euler]

    lo, hi = (mesh.bounds if len(faces) else (np.zeros(3), np.zeros(3)))
    area_faces = mesh.area_faces if len(faces) else np.zeros(0)
    watertight = bool(mesh.is_watertight) if len(faces) else False
    return {
        "watertight": watertight,
        "winding_consistent": bool(mesh.is_winding_consistent) if len(faces) else False,
        "is_volume": bool(mesh.is_volume) if len(faces) else False,
        "edge_manifold": edge_manifold,
        "vertex_manifold": bool(vertex_manifold),
        "manifold3d_status": status,
        "manifold": bool(edge_manifold and vertex_manifold and status == "NoError"),
        "shells": int(len(genus)),
        "genus": genus,
        "euler": euler,
        "volume_mm3": float(mesh.volume) if watertight else None,
        "area_mm2": float(area_faces.sum()),
        "bbox_min_mm": [float(v) for v in lo],
        "bbox_max_mm": [float(v) for v in hi],
        "extent_mm": [float(v) for v in np.asarray(hi) - np.asarray(lo)],
        "n_vertices": int(len(mesh.vertices)),
        "n_faces": int(len(faces)),
        "degenerate_faces": int(np.count_nonzero(area_faces <= 1e-12)),
    }


def require_qa(mesh: trimesh.Trimesh, stage: str, max_shells: int | None = 1) -> dict:
    """:func:`mesh_qa`, raising :class:`QAError` naming ``stage`` when the mesh is not a closed,
    consistently oriented, manifold solid with positive volume and at most ``max_shells`` shells."""
    qa = mesh_qa(mesh)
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
        if qa["manifold3d_status"] != "NoError":
            failed.append(f"manifold3d status {qa['manifold3d_status']}")
        if qa["volume_mm3"] is not None and qa["volume_mm3"] <= 0:
            failed.append(f"volume {qa['volume_mm3']:g} mm^3 is not positive (normals point inward)")
        if not qa["is_volume"] and not failed:
            failed.append("trimesh does not consider it a volume")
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


def snap_to_stl_precision(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh as a binary STL will hold it: vertices rounded to float32 and welded.

    Distinct float64 vertices closer than float32 resolution become one, and a sliver face
    whose corners then coincide is dropped. Checking this mesh (not the float64 one) means the
    QA written next to an STL is true of the STL. Returns ``mesh`` itself when nothing changes.
    """
    v32 = np.asarray(mesh.vertices, dtype=np.float32)
    uniq, inverse = np.unique(v32, axis=0, return_inverse=True)
    if len(uniq) == len(v32):
        return mesh
    faces = inverse.reshape(-1)[np.asarray(mesh.faces)]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    snapped = trimesh.Trimesh(uniq.astype(np.float64), faces[keep], process=False)
    snapped.remove_unreferenced_vertices()
    snapped.metadata["snapped_to_float32"] = {"vertices_welded": int(len(v32) - len(uniq)),
                                             "faces_dropped": int((~keep).sum())}
    return snapped


def write_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike) -> None:
    """Write ``mesh`` as binary STL (millimetres, LPS), atomically."""
    path, tmp = _atomic_target(path)
    try:
        data = trimesh.exchange.stl.export_stl(mesh)
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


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
