"""Mesh QA report, QA gate and atomic writers."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh

from mandible_scaffold.errors import QAError
from mandible_scaffold.meshqa import mesh_qa, require_qa, write_json, write_mesh


def test_sphere_and_torus_genus_volume_area():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    qa = mesh_qa(sphere)
    assert qa["watertight"] and qa["winding_consistent"] and qa["is_volume"] and qa["manifold"]
    assert qa["manifold3d_status"] == "NoError"
    assert qa["shells"] == 1 and qa["genus"] == [0] and qa["euler"] == [2]
    assert qa["volume_mm3"] == pytest.approx(4 / 3 * np.pi * 1000, rel=0.01)
    assert qa["area_mm2"] == pytest.approx(4 * np.pi * 100, rel=0.01)
    assert qa["extent_mm"] == pytest.approx([20, 20, 20], abs=0.1)
    torus = trimesh.creation.torus(major_radius=20, minor_radius=5)
    qt = mesh_qa(torus)
    assert qt["genus"] == [1] and qt["shells"] == 1
    json.dumps(qa), json.dumps(qt)  # JSON-ready


def test_two_shells_and_require_qa_limit():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(extents=(1, 1, 1))
    b.apply_translation([5, 0, 0])
    both = trimesh.util.concatenate([a, b])
    qa = mesh_qa(both)
    assert qa["shells"] == 2 and qa["genus"] == [0, 0]
    with pytest.raises(QAError, match=r"reconstruct.*2 shells"):
        require_qa(both, "reconstruct", max_shells=1)
    assert require_qa(both, "reconstruct", max_shells=2)["shells"] == 2


def test_open_inverted_and_nonmanifold_meshes_fail():
    box = trimesh.creation.box()
    open_box = box.copy()
    open_box.update_faces(np.arange(len(box.faces)) != 0)
    with pytest.raises(QAError, match="stage X.*not watertight"):
        require_qa(open_box, "stage X")
    inv = box.copy()
    inv.invert()
    with pytest.raises(QAError, match="not positive"):
        require_qa(inv, "stage Y")
    # Two cubes sharing one corner vertex: watertight and edge-manifold, not vertex-manifold.
    c = box.copy()
    c.apply_translation([1, 1, 1])
    touching = trimesh.util.concatenate([box, c])
    touching.merge_vertices()
    qa = mesh_qa(touching)
    assert qa["edge_manifold"] and not qa["vertex_manifold"] and not qa["manifold"]
    with pytest.raises(QAError, match="vertex-manifold"):
        require_qa(touching, "stage Z", max_shells=2)


def test_writers_are_atomic_and_binary_stl(tmp_path, monkeypatch):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    out = tmp_path / "sub" / "m.stl"
    write_mesh(mesh, out)
    raw = out.read_bytes()
    assert len(raw) == 84 + 50 * len(mesh.faces)  # binary STL layout
    back = trimesh.load(out)
    assert back.volume == pytest.approx(mesh.volume, rel=1e-5)
    write_json({"a": np.float32(1.5), "b": np.arange(3), "c": np.bool_(True)}, tmp_path / "r.json")
    assert json.loads((tmp_path / "r.json").read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": True}

    # A failing write leaves the previous file intact and no temporary file behind.
    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        write_mesh(trimesh.creation.box(), out)
    assert out.read_bytes() == raw
    assert sorted(p.name for p in out.parent.iterdir()) == ["m.stl"]


def test_snap_to_stl_precision_welds_float32_duplicates():
    import trimesh

    from mandible_scaffold.meshqa import snap_to_stl_precision

    box = trimesh.creation.box((10, 10, 10))
    assert snap_to_stl_precision(box) is box  # nothing to weld: unchanged
    # split one corner into two vertices 1e-9 mm apart, joined by a sliver face
    v = np.vstack([box.vertices, box.vertices[:1] + 1e-9])
    f = np.vstack([box.faces, [[0, 8, 1]]])
    mesh = trimesh.Trimesh(v, f, process=False)
    snapped = snap_to_stl_precision(mesh)
    assert len(snapped.vertices) == 8 and len(snapped.faces) == 12
    assert snapped.metadata["snapped_to_float32"] == {"vertices_welded": 1, "faces_dropped": 1}
    assert snapped.is_volume


def _trimesh_figures(m):
    labels = trimesh.graph.connected_component_labels(m.face_adjacency, node_count=len(m.faces))
    return {"watertight": m.is_watertight, "winding_consistent": m.is_winding_consistent, "is_volume": m.is_volume,
            "shells": int(labels.max()) + 1, "area_mm2": pytest.approx(m.area, rel=1e-9),
            "bbox_min_mm": pytest.approx(m.bounds[0].tolist()), "bbox_max_mm": pytest.approx(m.bounds[1].tolist())}


def test_array_qa_agrees_with_trimesh_on_good_and_bad_meshes():
    from mandible_scaffold.meshqa import mesh_qa_arrays

    box = trimesh.creation.box()
    b2 = box.copy()
    b2.apply_translation([3, 0, 0])
    open_box = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)
    inv = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)
    mixed = trimesh.Trimesh(box.vertices, np.vstack([box.faces[:6], box.faces[6:, ::-1]]), process=False)
    for m in (trimesh.creation.icosphere(3), trimesh.creation.torus(major_radius=5, minor_radius=1),
              trimesh.util.concatenate([box, b2]), open_box, inv, mixed):
        qa = mesh_qa_arrays(m.vertices, m.faces)
        for key, want in _trimesh_figures(m).items():
            assert qa[key] == want, key
        if m.is_watertight:
            assert qa["volume_mm3"] == pytest.approx(m.volume, rel=1e-9)


def test_manifold3d_check_is_skipped_above_the_limit_and_says_so():
    from mandible_scaffold.meshqa import mesh_qa_arrays

    sphere = trimesh.creation.icosphere(2)
    qa = mesh_qa_arrays(sphere.vertices, sphere.faces, manifold3d_max_faces=10)
    assert qa["manifold3d_status"] == "skipped" and qa["manifold"] and qa["vertex_manifold"]
    assert mesh_qa_arrays(sphere.vertices, sphere.faces)["manifold3d_status"] == "NoError"


def test_stl_written_once_with_digest_and_read_back_welded(tmp_path):
    import hashlib

    from mandible_scaffold.meshqa import read_stl_arrays, weld_float32

    mesh = trimesh.creation.torus(major_radius=20, minor_radius=5)
    sha = write_mesh(mesh, tmp_path / "t.stl", chunk=100)        # several chunks
    raw = (tmp_path / "t.stl").read_bytes()
    assert sha == hashlib.sha256(raw).hexdigest() and raw == trimesh.exchange.stl.export_stl(mesh)
    V, F, raw2 = read_stl_arrays(tmp_path / "t.stl")
    assert raw2 == raw and len(V) == len(mesh.vertices) and len(F) == len(mesh.faces)
    assert np.array_equal(V[F], mesh.vertices.astype(np.float32)[mesh.faces])
    u, inv = weld_float32(np.array([[1.0, 2, 3], [0, 0, -0.0], [1.0, 2, 3], [0, 0, 0], [1, 2, 3 + 1e-12]]))
    assert u.tolist() == [[1, 2, 3], [0, 0, 0]] and inv.tolist() == [0, 1, 0, 1, 0]
    (tmp_path / "bad.stl").write_bytes(raw[:-3])
    from mandible_scaffold.errors import InputError
    with pytest.raises(InputError, match="not a binary STL"):
        read_stl_arrays(tmp_path / "bad.stl")


def test_mesh_arrays_are_the_stl_welded_and_byte_stable(tmp_path):
    """The scaffold stage's indexed copy (scaffold.mesh.npz) equals what welding its STL gives,
    vertex order included (so the 3MF is the same either way), and is written byte-reproducibly."""
    from mandible_scaffold.meshqa import (read_mesh_arrays, read_stl_arrays, read_stl_welded, snap_to_stl_precision,
                                          stl_read_order, write_mesh_arrays)

    mesh = trimesh.creation.torus(major_radius=20, minor_radius=5)
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(mesh.vertices))          # vertex order unlike the faces' first use
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    shuffled = trimesh.Trimesh(mesh.vertices[perm], inv[mesh.faces], process=False)
    m = stl_read_order(snap_to_stl_precision(shuffled))
    assert m is not shuffled and stl_read_order(m) is m
    normals = np.empty((len(m.faces), 3), np.float32)
    qa = require_qa(m, "t", face_normals_out=normals)
    sha = write_mesh(m, tmp_path / "t.stl", face_normals=normals)
    assert sha == write_mesh(m, tmp_path / "u.stl")       # the QA's normals are the writer's own
    assert qa == mesh_qa(m)
    write_mesh_arrays(m, tmp_path / "t.mesh.npz", sha)
    V, F, info = read_mesh_arrays(tmp_path / "t.mesh.npz")
    Vs, Fs, raw = read_stl_arrays(tmp_path / "t.stl")
    assert np.array_equal(V, Vs) and np.array_equal(F, Fs)
    assert info == {"stl_sha256": sha, "stl_bytes": len(raw)}
    first = (tmp_path / "t.mesh.npz").read_bytes()
    write_mesh_arrays(m, tmp_path / "t.mesh.npz", sha)
    assert (tmp_path / "t.mesh.npz").read_bytes() == first
    v2, f2 = read_stl_welded(tmp_path / "t.stl", arrays=tmp_path / "t.mesh.npz")
    assert np.array_equal(v2, Vs) and np.array_equal(f2, Fs)
    # arrays of another mesh are not taken for this STL
    other = snap_to_stl_precision(trimesh.creation.icosphere(2))
    write_mesh_arrays(other, tmp_path / "o.mesh.npz", "0" * 64)
    v3, f3 = read_stl_welded(tmp_path / "t.stl", arrays=tmp_path / "o.mesh.npz")
    assert np.array_equal(f3, Fs)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    from mandible_scaffold.errors import InputError
    with pytest.raises(InputError, match="not a mesh arrays file"):
        read_mesh_arrays(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="float32-exact"):
        write_mesh_arrays(trimesh.Trimesh(mesh.vertices + 1e-9, mesh.faces, process=False), tmp_path / "x.npz", sha)


def test_pinched_vertex_of_a_closed_mesh_is_not_vertex_manifold():
    """Two closed boxes sharing one corner: every edge in two faces, consistent winding, but that
    vertex joins two fans. The fan walk and its fallback (component count) agree."""
    from mandible_scaffold.meshqa import _one_fan_per_vertex, mesh_qa_arrays

    a = trimesh.creation.box(extents=(1, 1, 1))
    a.apply_translation(-a.bounds[0])                       # corner at the origin, box in +
    b = a.copy()
    b.apply_translation(-b.bounds[1])                       # corner at the origin, box in -
    V = np.vstack([a.vertices, b.vertices])
    F = np.vstack([a.faces, b.faces + len(a.vertices)])
    uniq, inv = np.unique(V.round(9), axis=0, return_inverse=True)
    qa = mesh_qa_arrays(uniq, inv.reshape(-1)[F])
    assert qa["watertight"] and qa["winding_consistent"] and not qa["vertex_manifold"] and not qa["manifold"]
    sphere = trimesh.creation.icosphere(3)
    assert mesh_qa_arrays(sphere.vertices, sphere.faces)["vertex_manifold"]

    def corner_cycle(V, F):
        a_, b_ = F.ravel(), F[:, [1, 2, 0]].ravel()
        key = np.minimum(a_, b_) * len(V) + np.maximum(a_, b_)
        order = np.argsort(key)
        twin = np.empty(F.size, np.int64)
        twin[order[0::2]], twin[order[1::2]] = order[1::2], order[0::2]
        return twin[np.arange(F.size).reshape(-1, 3)[:, [2, 0, 1]].ravel()], a_

    for verts, faces, want in ((uniq, inv.reshape(-1)[F], False), (sphere.vertices, sphere.faces, True)):
        nxt, cv = corner_cycle(verts, np.asarray(faces, np.int64))
        assert _one_fan_per_vertex(nxt, cv, len(verts)) is want
        assert _one_fan_per_vertex(nxt, cv, len(verts), max_steps=1) is want


def test_shells_split_a_cavity_off_its_solid():
    # manifold3d 3.x decompose() did this, 4.0 keeps the void with the cube: shells() does it in both
    import manifold3d as m3

    from mandible_scaffold.meshqa import shells

    hollow = m3.Manifold.cube([10, 10, 10]) - m3.Manifold.cube([2, 2, 2]).translate([4, 4, 4])
    two = hollow + m3.Manifold.cube([3, 3, 3]).translate([20, 0, 0])
    vols = sorted(round(s.volume(), 6) for s in shells(two))
    assert vols == [-8.0, 27.0, 1000.0]
    assert all(s.status() == m3.Error.NoError for s in shells(two))
    solid = m3.Manifold.cube([1, 1, 1])
    assert [round(s.volume(), 6) for s in shells(solid)] == [1.0]


def _tilted_prism():
    """A 96-gon prism (flat caps triangulated as polygons) in a tilted frame, and its rotation."""
    from mandible_scaffold.repair.defect import Sweep, loft_mesh

    t = np.linspace(0, 2 * np.pi, 96, endpoint=False)
    r = 5 + 0.3 * np.sin(3 * t)
    loop = np.c_[r * np.cos(t), 0.6 * r * np.sin(t)]
    R = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 0.5])[:3, :3]
    rings = np.array([np.c_[loop, np.full(96, z)] for z in np.linspace(0, 10, 6)]) @ R.T
    return loft_mesh(Sweep(rings, rings.mean(axis=1), np.linspace(0, 1, 6)))


def test_self_intersection_ignores_rounding_and_finds_real_crossings():
    """pymeshlab's face-face test alone flags the coplanar triangles of a flat cap in a tilted frame
    (dozens of faces on this prism) and contacts within float precision; those are not crossings.
    Two interpenetrating spheres in one mesh and a vertex pushed out through the far side are."""
    import pymeshlab

    from mandible_scaffold.meshqa import self_intersecting_faces

    prism = _tilted_prism()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(prism.vertices, prism.faces))
    ms.compute_selection_by_self_intersections_per_face()
    assert ms.current_mesh().selected_face_number() > 0          # the raw test's false positives
    assert self_intersecting_faces(prism.vertices, prism.faces).sum() == 0

    a = trimesh.creation.icosphere(3, radius=5.0)
    for shift, crossing in ((6.0, True), (10.0 - 5e-4, False)):  # 4 mm into each other; 0.5 µm
        b = a.copy()
        b.apply_translation([shift, 0, 0])
        both = trimesh.util.concatenate([a, b])
        n = int(self_intersecting_faces(both.vertices, both.faces).sum())
        assert (n > 50) if crossing else (n == 0), (shift, n)

    s = trimesh.creation.icosphere(3, radius=10.0)
    v = s.vertices.copy()
    v[0] *= -1.5                                  # through the sphere and out of its far side
    assert self_intersecting_faces(v, s.faces).sum() >= 6
    v = s.vertices.copy()
    v[0] *= -0.5                                  # a deep dimple: inside, crossing nothing
    assert self_intersecting_faces(v, s.faces).sum() == 0


def test_loft_caps_triangulate_a_non_star_section_without_overlap():
    """A crescent section's vertex mean lies outside it: a fan from there double-covers the cap.
    The cap triangles must tile the polygon exactly (their areas sum to its area)."""
    from mandible_scaffold.repair.defect import Sweep, loft_mesh

    a = np.linspace(-2.4, 2.4, 48)
    loop = np.r_[np.c_[5 * np.cos(a), 5 * np.sin(a)], np.c_[3 * np.cos(a[::-1]), 3 * np.sin(a[::-1])]]
    rings = np.array([np.c_[loop, np.full(len(loop), z)] for z in np.linspace(0, 10, 6)])
    m = loft_mesh(Sweep(rings, rings.mean(axis=1), np.linspace(0, 1, 6)))
    area = 0.5 * abs(np.dot(loop[:, 0], np.roll(loop[:, 1], -1)) - np.dot(loop[:, 1], np.roll(loop[:, 0], -1)))
    assert m.is_volume
    assert m.volume == pytest.approx(10 * area, rel=1e-9)
    cap = np.abs(m.face_normals[:, 2]) > 0.999
    assert m.area_faces[cap].sum() == pytest.approx(2 * area, rel=1e-9)
    assert len(m.vertices) == rings.shape[0] * rings.shape[1]     # no centre vertex


def test_vertices_an_stl_would_weld_are_moved_apart():
    from mandible_scaffold.scaffold.lattice import edges_paired
    from mandible_scaffold.meshqa import separate_float32_coincident, snap_to_stl_precision
    from mandible_scaffold.tolerances import BOOLEAN_SIMPLIFY_MM

    # two cubes touching along an edge (each with its own vertices there: closed in float64, a
    # non-manifold edge once an STL welds them), and two more whose shared edge is 0.1 nm off, below
    # float32 resolution there
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = a.copy()
    b.apply_translation((1, 1, 0))
    c = a.copy()
    c.apply_translation((3, 3 + 1e-7, 0))
    d = a.copy()
    d.apply_translation((4, 4, 0))
    mesh = trimesh.util.concatenate([a, b, c, d])
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    assert edges_paired(F, len(V))
    assert not edges_paired(np.asarray(snap_to_stl_precision(trimesh.Trimesh(V, F, process=False)).faces),
                          len(V))
    V2, moved = separate_float32_coincident(V, F)
    assert moved == 4
    step = np.linalg.norm(V2 - V, axis=1)
    assert np.count_nonzero(step) == 4 and np.allclose(step[step > 0], BOOLEAN_SIMPLIFY_MM)
    snapped = snap_to_stl_precision(trimesh.Trimesh(V2, F, process=False))
    assert len(snapped.vertices) == len(V) and snapped.is_volume
    assert abs(snapped.volume - 4.0) < 1e-3
    # nothing to weld: the same array back
    V3, moved = separate_float32_coincident(np.asarray(a.vertices), np.asarray(a.faces))
    assert moved == 0 and np.array_equal(V3, a.vertices)



def test_separate_float32_coincident_parts_a_cluster_that_moves_together():
    """Three vertices at one position, two of them with the same faces around (two copies of a box
    touching a third at a corner): one round moves both copies' corners by the same vector, to one
    float32 position again (as five vertices within 1e-6 mm of a Boolean's sliver did on a
    real-chin midline prosthesis: the scaffold STL then had two edges of four faces). The rounds
    repeat for the vertices still shared, so every float32 position is distinct."""
    from mandible_scaffold.meshqa import separate_float32_coincident, weld_float32

    a = trimesh.creation.box(extents=(1, 1, 1))
    b = a.copy()
    b.apply_translation((1, 1, 1))
    mesh = trimesh.util.concatenate([a, b, b.copy()])
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    V2, moved = separate_float32_coincident(V, F)
    assert len(weld_float32(V2)[0]) == len(V)
    assert moved == 8 + 1 + 1          # the copy's 8, the first box's corner, then one of the pair again
    assert np.linalg.norm(V2 - V, axis=1).max() < 2.5 * 1e-4


def test_read_stl_solid_gives_trimesh_load_s_arrays(tmp_path):
    """The scaffold stage reads its prosthesis without trimesh: the same arrays trimesh.load gives."""
    import trimesh

    from mandible_scaffold.meshqa import read_stl_solid, write_mesh
    from mandible_scaffold.scaffold.lattice import bone_like_solid

    mesh = bone_like_solid(subdivisions=4)
    stl = tmp_path / "p.stl"
    write_mesh(mesh, stl)
    V, F = read_stl_solid(stl, "scaffold")
    ref = trimesh.load(stl, force="mesh", process=True)
    assert V.dtype == np.float64 and F.dtype == np.int64
    assert np.array_equal(V, ref.vertices) and np.array_equal(F, ref.faces)
    ascii_stl = tmp_path / "a.stl"
    ascii_stl.write_text(trimesh.exchange.stl.export_stl_ascii(ref))     # not binary: through trimesh
    V2, F2 = read_stl_solid(ascii_stl, "scaffold")
    assert len(F2) == len(F) and np.allclose(V2[F2], V[F], atol=1e-5)


