"""Cartesian lattice scaffold (paper §4.1): tiled unit-cell negative, one Boolean, checks."""

import manifold3d as m3d
import numpy as np
import pytest
import trimesh
from pydantic import ValidationError

from mandible_scaffold.scaffold import lattice as L
from mandible_scaffold.scaffold import porosity as po
from mandible_scaffold.errors import ConfigError, InputError, QAError
from mandible_scaffold.config import LatticeSettings

COARSE = {"radius_mm": 1.0, "spacing_mm": 3.0, "segments": 32}


def _valid(mesh):
    assert mesh.is_volume
    man = L._to_manifold(mesh.vertices, mesh.faces)
    assert man.status() == m3d.Error.NoError
    return man


@pytest.fixture(scope="module")
def cube():
    c = trimesh.creation.box(extents=(20, 20, 20))
    c.apply_translation((10, 10, 10))
    return c


def test_cube_scaffold_valid_and_porosity(cube):
    # t = 2.5 divides the 20 mm side: the cube holds whole periods, so its porosity is the cell's
    s = {"radius_mm": 0.8, "spacing_mm": 2.5, "segments": 32, "origin_mm": (0.3, 0.7, 1.1)}
    scaffold, negative, rep = L.make_scaffold(cube, s)
    man = _valid(scaffold)
    _valid(negative)
    assert len(man.decompose()) == 1
    assert rep["shells"]["solid_found"] == 1 and rep["shells"]["cavities"] == 0
    assert rep["cells"]["interior"] > 0 and "interior cells tiled directly" in rep["method"]
    assert rep["fragments_removed"] == 0 and rep["all_pores_open"]
    assert scaffold.volume == pytest.approx(rep["volume_scaffold_mm3"], rel=1e-9)
    poly = po.theoretical_polygonal(0.8, 2.5, 32)["porosity"]
    assert abs(rep["porosity_mesh"] - poly) < 1e-6
    assert negative.volume == pytest.approx(rep["volume_negative_mm3"], rel=1e-9)
    assert rep["triangles"]["negative"] == rep["estimate"]["negative_triangles"]
    assert rep["triangles"]["scaffold"] <= rep["estimate"]["scaffold_triangles"]


def test_cube_paper_lattice(cube):
    # paper lattice t = 3, r = 1 on 20 mm (not a whole number of periods): the porosity depends on
    # the lattice phase; averaged over phases it is the cell's. The default phase (node at the
    # centre) puts channels tangent to the faces: the corner slivers float and are removed.
    poly = po.theoretical_polygonal(1.0, 3.0, 32)["porosity"]
    scaffold, _, rep = L.make_scaffold(cube, COARSE, with_negative=False)
    man = _valid(scaffold)
    assert len(man.decompose()) == 1 and rep["shells"]["solid_kept"] == 1
    assert rep["fragments_removed"] == 80 and rep["fragments_volume_mm3"] > 0
    phases = []
    for o in np.arange(6) * 0.5:
        _, _, r = L.make_scaffold(cube, dict(COARSE, origin_mm=(o, o, o)), with_negative=False)
        phases.append(r["porosity_mesh"])
    assert max(phases) - min(phases) > 0.05
    assert abs(np.mean(phases) - poly) < 0.005


def test_tiled_equals_plain_boolean_in_a_box():
    s = {"radius_mm": 0.7, "spacing_mm": 2.0, "segments": 12, "origin_mm": (0.3, -0.2, 0.1)}
    lo, hi = (-3.0, -2.0, -1.5), (4.0, 3.0, 2.5)
    tiled = L.build_negative(lo, hi, s)
    plain = L.build_negative_plain(lo, hi, s)
    assert tiled.is_volume and plain.status() == m3d.Error.NoError
    assert tiled.volume == pytest.approx(plain.volume(), rel=1e-6)
    est = L.estimate_triangles(lo, hi, s)
    assert est["negative_triangles"] == len(tiled.faces)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=2.4)
    ball.apply_translation((0.5, 0.4, 0.5))
    pm = L._to_manifold(ball.vertices, ball.faces)
    a = pm - L._to_manifold(tiled.vertices, tiled.faces)
    b = pm - plain
    assert a.status() == b.status() == m3d.Error.NoError
    assert a.volume() == pytest.approx(b.volume(), rel=1e-6)


def test_make_scaffold_equals_plain_batch_subtract():
    box = trimesh.creation.box(extents=(9.0, 7.0, 6.0))
    box.apply_transform(trimesh.transformations.rotation_matrix(0.3, (1, 2, 3)))
    s = {"radius_mm": 0.5, "spacing_mm": 1.5, "segments": 8}
    scaffold, _, rep = L.make_scaffold(box, s, with_negative=False)
    assert rep["cells"]["interior"] > 0
    _valid(scaffold)
    plain = L.make_scaffold_plain(box, s)
    # the plain result keeps the floating slivers that make_scaffold removes (and reports)
    assert len(plain.decompose()) == 1 + rep["fragments_removed"]
    assert scaffold.volume + rep["fragments_volume_mm3"] == pytest.approx(plain.volume(), rel=1e-9)


def test_sample_solid_coarse():
    solid = L.bone_like_solid(subdivisions=5)
    assert solid.is_volume and solid.volume == pytest.approx(12800, rel=0.01)
    assert np.allclose(solid.extents, (50, 30, 20))
    scaffold, negative, rep = L.make_scaffold(solid, COARSE)
    _valid(scaffold)
    assert 0.55 < rep["porosity_mesh"] < 0.68
    assert scaffold.volume == pytest.approx(solid.volume * (1 - rep["porosity_mesh"]), rel=1e-9)
    assert rep["shells"]["solid_kept"] == 1 and rep["enclosed_pores"] == 0


def test_rotated_and_principal_frames():
    box = trimesh.creation.box(extents=(12.0, 9.0, 7.5))
    _, _, ref = L.make_scaffold(box, COARSE, with_negative=False)
    R = trimesh.transformations.euler_matrix(*np.radians([10, 20, 30]), axes="sxyz")
    turned = box.copy()
    turned.apply_transform(R)
    s_rot = dict(COARSE, frame="rotation", rotation_deg=(10, 20, 30))
    sc, neg, rep = L.make_scaffold(turned, s_rot)
    _valid(sc)
    assert rep["porosity_mesh"] == pytest.approx(ref["porosity_mesh"], abs=1e-9)
    sc2, _, rep2 = L.make_scaffold(turned, dict(COARSE, frame="principal"), with_negative=False)
    _valid(sc2)
    assert rep2["porosity_mesh"] == pytest.approx(ref["porosity_mesh"], abs=1e-6)


def test_floating_fragments_are_removed():
    # a 1 mm plate centred on a channel plane: the channels cut it into separate 1 x 1 mm squares
    plate = trimesh.creation.box(extents=(8.0, 8.0, 1.0))
    sc, _, rep = L.make_scaffold(plate, dict(COARSE, origin_mm=(0.0, 0.0, 0.0)), with_negative=False)
    assert rep["fragments_removed"] > 0 and rep["fragments_volume_mm3"] > 0
    assert any("floating fragment" in w for w in rep["warnings"])
    man = _valid(sc)
    assert len(man.decompose()) == 1


def test_validation_errors():
    with pytest.raises(ValidationError, match="spacing_mm/2"):
        LatticeSettings(radius_mm=1.5, spacing_mm=3.0)
    cube = trimesh.creation.box(extents=(10, 10, 10))
    with pytest.raises(ConfigError, match="struts between them vanish"):
        L.make_scaffold(cube, {"radius_mm": 1.6, "spacing_mm": 3.0})
    with pytest.raises(ConfigError, match="segments"):
        L.make_scaffold(cube, {"radius_mm": 1.0, "spacing_mm": 3.0, "segments": 6})
    with pytest.raises(ConfigError, match="larger spacing_mm"):
        L.make_scaffold(cube, dict(COARSE, max_triangles=10_000))
    with pytest.raises(ConfigError, match="max_triangles"):
        L.build_negative((0, 0, 0), (100, 100, 100), dict(COARSE, max_triangles=10_000))
    with pytest.raises(ValidationError, match="rotation_deg"):
        LatticeSettings(rotation_deg=(0, 0, 10))
    # a small solid inside a strut: the negative misses it
    tiny = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    tiny.apply_translation((1.5, 1.5, 1.5))
    with pytest.raises(QAError, match="misses"):
        L.make_scaffold(tiny, dict(COARSE, origin_mm=(0.0, 0.0, 0.0)))
    # an open mesh is not a prosthesis
    open_box = trimesh.Trimesh(cube.vertices, cube.faces[:-1], process=False)
    with pytest.raises(InputError, match="my_prosthesis.stl.*not watertight"):
        L.make_scaffold(open_box, COARSE, name="my_prosthesis.stl")


def test_edge_pairing_agrees_with_trimesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    assert L.edges_paired(m.faces, len(m.vertices))
    flipped = m.faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert not L.edges_paired(flipped, len(m.vertices))
    assert not L.edges_paired(m.faces[1:], len(m.vertices))
    assert not L.edges_paired(np.concatenate([m.faces, m.faces]), len(m.vertices))
    assert L.winding_number([[0, 0, 0], [3, 0, 0]], m.vertices, m.faces) == pytest.approx([1, 0], abs=1e-9)


def test_merged_walls_same_solid_fewer_triangles(cube):
    # re-triangulating the channel sides across shared walls keeps the solid and halves those strips
    s = {"radius_mm": 0.7, "spacing_mm": 2.0, "segments": 12, "origin_mm": (0.3, -0.2, 0.1)}
    cell = L.unit_cell(0.7, 2.0, 12)
    cells = np.argwhere(np.ones((4, 3, 3), bool)) - 1
    origin = np.array(s["origin_mm"])
    plain_t = L.tile_cells(cell, cells, origin, caps=True)
    merged = L.tile_cells(cell, cells, origin, caps=True, merge_shared=True)
    a = trimesh.Trimesh(merged.vertices, merged.faces, process=False)
    assert a.is_volume and _valid(a).volume() == pytest.approx(len(cells) * cell.volume, rel=1e-12)
    wm = L.wall_merge(0.7, 2.0, 12)
    walls = (3 * 3 * 3, 4 * 2 * 3, 4 * 3 * 2)          # shared walls of 4 x 3 x 3 cells, per axis
    shared = sum(walls)
    removed = sum(w * (len(wm.drop_plus[a]) + len(wm.drop_minus[a]) - len(wm.faces[a])) for a, w in enumerate(walls))
    assert shared == 75 and len(plain_t.faces) - len(merged.faces) == removed > 0
    assert len(merged.vertices) == len(plain_t.vertices) - 75 * 12                # shared rings dropped
    # the same negative: same Boolean result against a ball
    ball = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    ball.apply_translation(origin + (1.0, 0.5, 0.5))
    pm = L._to_manifold(ball.vertices, ball.faces)
    va = (pm - L._to_manifold(merged.vertices, merged.faces)).volume()
    vb = (pm - L._to_manifold(plain_t.vertices, plain_t.faces)).volume()
    assert va == pytest.approx(vb, rel=1e-12)
    # the scaffold: close to the plain Boolean's triangle count (it was ~1.9x before merging)
    sc, _, rep = L.make_scaffold(cube, dict(s, segments=32), with_negative=False)
    plain = L.make_scaffold_plain(cube, dict(s, segments=32))
    assert len(sc.faces) < 1.3 * plain.num_tri()
    assert sc.volume + rep["fragments_volume_mm3"] == pytest.approx(plain.volume(), rel=1e-9)


# --------------------------------------------------------------------------- issue 9: lean stage, memory


@pytest.fixture(scope="module")
def small_solid():
    return L.bone_like_solid(size_mm=(16.0, 10.0, 8.0), subdivisions=4, center=(3.0, -2.0, 1.0))


FINE_SMALL = {"radius_mm": 0.3, "spacing_mm": 1.0, "segments": 8}


def test_negative_as_cells_is_the_negative_and_reproducible(small_solid, tmp_path):
    sc, neg, rep = L.make_scaffold(small_solid, FINE_SMALL, with_negative=True)
    sc2, cells, rep2 = L.make_scaffold(small_solid, FINE_SMALL, with_negative="cells", check_result=False)
    assert np.array_equal(sc.vertices, sc2.vertices) and np.array_equal(sc.faces, sc2.faces)
    assert len(cells.cells) == rep["cells"]["surface"] + rep["cells"]["interior"]
    cells.save(tmp_path / "a.npz")
    cells.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = L.NegativeCells.load(tmp_path / "a.npz").mesh()
    assert np.array_equal(back.vertices, neg.vertices) and np.array_equal(back.faces, neg.faces)
    assert back.is_volume and back.volume == pytest.approx(cells.volume_mm3, rel=1e-9)
    assert (tmp_path / "a.npz").stat().st_size < 50 * len(cells.cells) + 2000
    # the tiled Boolean negative's triangles are known before it is built
    assert rep["estimate"]["boolean_negative_triangles"] == rep["triangles"]["boolean_negative"]
    with pytest.raises(InputError, match="not a lattice negative"):
        (tmp_path / "bad.npz").write_bytes(b"nonsense")
        L.NegativeCells.load(tmp_path / "bad.npz")


def test_memory_estimate_refuses_with_estimate_limit_and_what_to_change(small_solid):
    _, _, rep = L.make_scaffold(small_solid, FINE_SMALL, with_negative=False)
    mem = rep["memory_estimate"]
    assert mem["peak_mb"] >= mem["base_mb"] + max(mem["boolean_mb"], mem["assemble_qa_mb"]) - 1
    limit = 0.5 * mem["peak_mb"] / 1000
    with pytest.raises(ConfigError, match=r"about [\d.]+ GB.*above the limit of .* GB \(rule mem\).*larger spacing_mm"):
        L.make_scaffold(small_solid, FINE_SMALL, memory_limit_gb=limit, memory_limit_source="rule mem")
    with pytest.raises(ConfigError, match=r"lattice\.max_memory_gb"):
        L.make_scaffold(small_solid, dict(FINE_SMALL, max_memory_gb=limit))
    L.make_scaffold(small_solid, dict(FINE_SMALL, max_memory_gb=2 * mem["peak_mb"] / 1000), with_negative=False)


def test_scaffold_stage_writes_cells_qa_and_digest(small_solid, tmp_path):
    import hashlib
    import json

    from mandible_scaffold.meshqa import write_mesh
    from mandible_scaffold.workflow.pipeline import run_scaffold

    write_mesh(small_solid, tmp_path / "prosthesis.stl")
    out = tmp_path / "out"
    (out).mkdir()
    (out / "negative.stl").write_bytes(b"stale")
    run_scaffold(LatticeSettings(**FINE_SMALL, negative="cells"), tmp_path / "prosthesis.stl", out / "negative.npz",
                 out / "scaffold.stl", out / "scaffold.qa.json")
    qa = json.loads((out / "scaffold.qa.json").read_text())
    raw = (out / "scaffold.stl").read_bytes()
    assert qa["stl"]["sha256"] == hashlib.sha256(raw).hexdigest() and len(raw) == qa["stl"]["bytes"]
    assert qa["watertight"] and qa["is_volume"] and qa["shells"] == 1 and qa["manifold3d_status"] == "NoError"
    assert not (out / "negative.stl").exists(), "a stale negative mesh must not survive"
    assert qa["negative"]["cells"] == qa["report"]["cells"]["surface"] + qa["report"]["cells"]["interior"]
    back = trimesh.load(out / "scaffold.stl")
    assert back.is_volume and back.volume == pytest.approx(qa["volume_mm3"], rel=1e-9)
    first = raw
    run_scaffold(LatticeSettings(**FINE_SMALL, negative="mesh"), tmp_path / "prosthesis.stl", out / "negative.npz",
                 out / "scaffold.stl", out / "scaffold.qa.json")
    assert (out / "scaffold.stl").read_bytes() == first, "reruns must give the same bytes"
    neg = trimesh.load(out / "negative.stl")
    assert neg.is_volume and neg.volume == pytest.approx(qa["negative"]["volume_mm3"], rel=1e-5)
    with pytest.raises(ConfigError, match="resources.mem_mb"):
        run_scaffold(LatticeSettings(**FINE_SMALL), tmp_path / "prosthesis.stl", out / "negative.npz",
                     out / "scaffold.stl", out / "scaffold.qa.json", mem_mb=1)


def test_sliver_voids_are_told_from_enclosed_pores():
    # a solid with two closed voids: a 4 µm thin pocket (what a channel grazing the surface leaves)
    # and a 0.5 mm pore; only the pocket is a sliver
    from mandible_scaffold.scaffold.lattice import _sliver_voids

    outer = trimesh.creation.box(extents=(10, 10, 10))
    pocket = trimesh.creation.box(extents=(0.5, 0.5, 0.004))
    pore = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    pocket.apply_translation((2, 0, 0))
    pore.apply_translation((-2, 0, 0))
    pocket.invert()
    pore.invert()
    parts = [outer, pocket, pore]
    verts = np.vstack([p.vertices for p in parts])
    offs = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    faces = np.vstack([p.faces + o for p, o in zip(parts, offs)])
    face_shell = np.concatenate([np.full(len(p.faces), k) for k, p in enumerate(parts)])
    shell_vol = np.array([p.volume for p in parts])
    assert shell_vol[1] < 0 and shell_vol[2] < 0
    assert _sliver_voids(verts, faces, face_shell, shell_vol, np.array([1, 2])).tolist() == [1]


# --------------------------------------------------------------------------- surface cells: exact test


def _clip_meets(tri, centre, half):
    """Reference for triangles_meet_boxes: clip the triangle by the box's six planes (Sutherland-
    Hodgman); something is left iff the two meet."""
    poly = [np.asarray(p, float) - centre for p in tri]
    for axis in range(3):
        for sign in (1.0, -1.0):
            out = []
            for i, a in enumerate(poly):
                b = poly[(i + 1) % len(poly)]
                da, db = half - sign * a[axis], half - sign * b[axis]
                if da >= 0:
                    out.append(a)
                if (da >= 0) != (db >= 0):
                    out.append(a + (b - a) * (da / (da - db)))
            poly = out
            if not poly:
                return False
    return True


def test_triangle_box_test_agrees_with_clipping():
    rng = np.random.default_rng(3)
    tri = rng.uniform(-2.0, 2.0, (3000, 3, 3)) * rng.uniform(0.1, 1.5, (3000, 1, 1))
    centre = rng.uniform(-1.0, 1.0, (3000, 3))
    got = L.triangles_meet_boxes(tri, centre, 0.5)
    # cases within 1e-6 of touching are either answer; all others must agree with the clip
    grown = np.array([_clip_meets(t, c, 0.5 + 1e-6) for t, c in zip(tri, centre)])
    shrunk = np.array([_clip_meets(t, c, 0.5 - 1e-6) for t, c in zip(tri, centre)])
    sure = grown == shrunk
    assert sure.sum() > 2900 and 0.1 < grown.mean() < 0.9
    assert np.array_equal(got[sure], grown[sure])


def test_surface_cells_follow_the_surface_not_its_triangulation():
    # a box turned 45 deg about two axes: its big faces' bounding boxes span whole slabs of cells
    box = trimesh.creation.box(extents=(12.0, 9.0, 7.0))
    box.apply_transform(trimesh.transformations.euler_matrix(0.6, 0.7, 0.3))
    t, origin = 1.0, np.array([0.1, 0.2, 0.3])
    cls = L.classify_cells(box.vertices, box.faces, origin, t)
    fine = box.subdivide().subdivide().subdivide()
    cls_fine = L.classify_cells(fine.vertices, fine.faces, origin, t)
    assert np.array_equal(cls["surface"], cls_fine["surface"])
    assert np.array_equal(cls["interior"], cls_fine["interior"])
    # every cell left out of the Boolean is farther from the surface than its grown box reaches,
    # and every surface cell is close to it
    half = 0.5 * t + L.tol.LATTICE_CELL_MARGIN_REL * t
    q = np.argwhere(np.ones(tuple(cls["shape"]), bool))
    centres = origin + (q + cls["offset"]) * t
    dist = np.abs(trimesh.proximity.signed_distance(fine, centres))
    s = cls["surface"].ravel()
    assert dist[~s].min() > half and dist[s].max() <= np.sqrt(3) * half
    inside = box.contains(centres)
    assert np.array_equal(cls["interior"].ravel(), inside & ~s)
    # the bounding-box rule would have sent far more cells through the Boolean
    assert s.sum() < 0.7 * len(np.unique(np.concatenate([
        np.argwhere(np.ones(np.floor((tr.max(0) + half - origin) / t + 0.5).astype(int)
                            - np.floor((tr.min(0) - half - origin) / t + 0.5).astype(int) + 1, bool))
        + np.floor((tr.min(0) - half - origin) / t + 0.5).astype(int) for tr in box.vertices[box.faces]]), axis=0))




def test_surface_cell_mask_equals_every_pair_tested():
    """The one-candidate shortcut and the skip of cells already marked change nothing: the mask is
    the one every (triangle, candidate cell) pair through the box test gives."""
    rng = np.random.default_rng(5)
    # small triangles (most have one candidate cell) and long ones (many candidates)
    centre = rng.uniform(-6.0, 6.0, (4000, 1, 3))
    tri = centre + rng.normal(size=(4000, 3, 3)) * np.where(rng.random((4000, 1, 1)) < 0.8, 0.15, 2.5)
    t, margin, origin = 1.3, 0.065, np.array([0.05, -0.2, 0.11])
    lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
    i0, i1 = L._cell_range(lo, hi, origin, t, margin)
    shape = i1 - i0 + 1
    got = L._surface_cell_mask(tri, origin, t, margin, i0, shape, pairs_per_chunk=5000)
    q = np.argwhere(np.ones(tuple(shape), bool))
    want = np.zeros(tuple(shape), bool)
    for cell in np.array_split(q, 40):
        pairs_t = np.repeat(np.arange(len(tri)), len(cell))
        pairs_c = np.tile(cell, (len(tri), 1))
        hit = L.triangles_meet_boxes(tri[pairs_t], origin + (pairs_c + i0) * t, 0.5 * t + margin)
        want[tuple(pairs_c[hit].T)] = True
    assert 0.05 < want.mean() < 0.95
    assert np.array_equal(got, want)
