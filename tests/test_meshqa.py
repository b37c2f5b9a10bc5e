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
