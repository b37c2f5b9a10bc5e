"""The symphysis atlas (issue 27): clinical anterior arches, and the median chin they add to a loft."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mandible_scaffold.errors import InputError
from mandible_scaffold.repair import symphysis_atlas as sa

PLANE = {"point": [0.0, 0.0, 0.0], "normal": [1.0, 0.0, 0.0]}


def _chin(factor: float, scale: float = 1.0) -> trimesh.Trimesh:
    """The synthetic mandible (x left-right, -y anterior, z superior) whose symphysis is ``factor``
    taller than its body, as in tests/test_shape_model.py, scaled by ``scale`` about the origin."""
    from mandible_scaffold.repair.model import synthetic_mandible

    m = synthetic_mandible()
    v = np.asarray(m.vertices, float).copy()
    v[:, 2] = v[:, 2] * (1 + factor * np.exp(-(v[:, 0] / 9.0) ** 2) * (v[:, 1] < -30))
    mesh = trimesh.Trimesh(v * scale, m.faces, process=False)
    assert mesh.is_volume
    return mesh


@pytest.fixture(scope="module")
def chin_atlas(tmp_path_factory):
    """An atlas of three synthetic patients with chins 20, 30 and 40 % taller than the body."""
    shapes = [sa.atlas_shape(_chin(f), PLANE, f"chin{k}", f"patient{k}") for k, f in enumerate((0.2, 0.3, 0.4))]
    path = tmp_path_factory.mktemp("atlas") / "atlas.npz"
    sa.save_atlas(shapes, path)
    return path


def test_atlas_round_trip_mirrors_and_leaves_a_patient_out(chin_atlas):
    shapes = sa.load_atlas(chin_atlas)
    assert [s.name for s in shapes] == ["chin0", "chin0~m", "chin1", "chin1~m", "chin2", "chin2~m"]
    own, mirrored = shapes[2], shapes[3]
    # the mirror is the shape reflected across its own plane: its surface closes the same way (outward
    # normals) and its arch runs the other way, s -> -s
    assert np.allclose(mirrored.mesh.vertices[:, 0], -own.mesh.vertices[:, 0], atol=1e-4)
    assert np.allclose(mirrored.mesh.area, own.mesh.area)
    assert np.allclose(mirrored.mesh.face_normals[:, 0], -own.mesh.face_normals[:, 0], atol=1e-5)
    for s0 in (-30.0, -5.0, 12.0, 40.0):
        p, t = own.line.at(s0)
        pm, tm = mirrored.line.at(-s0)
        assert np.allclose(pm, p * [-1, 1, 1], atol=1e-4)
        assert np.allclose(tm, t * [1, -1, -1], atol=1e-4)     # +s of the mirror is the reflected -s
    # clipped to the anterior arch: nothing further than the reach along it
    assert sa.arc_length_of(own.line, own.mesh.vertices[np.argmax(own.mesh.vertices[:, 1])]) <= 50.5
    kept = sa.load_atlas(chin_atlas, exclude_patients=("patient1",), mirrored=False)
    assert [s.name for s in kept] == ["chin0", "chin2"]
    with pytest.raises(InputError, match="no shape left"):
        sa.load_atlas(chin_atlas, exclude_patients=("patient0", "patient1", "patient2"))
    with pytest.raises(InputError, match="symphysis_atlas build"):
        sa.load_atlas(chin_atlas.with_name("missing.npz"))


def test_cut_planes_point_out_of_each_stump_into_the_gap(chin_atlas):
    shape = sa.load_atlas(chin_atlas, mirrored=False)[0]
    (pa, na), (pb, nb) = sa.cut_planes(shape, (-15.0, 15.0))
    assert (pb - pa) @ na > 20 and (pa - pb) @ nb > 20
    assert abs(sa.arc_length_of(shape.line, pa) + 15.0) < 0.2 and abs(sa.arc_length_of(shape.line, pb) - 15.0) < 0.2


def test_atlas_fill_rebuilds_a_chin_of_another_size(chin_atlas, monkeypatch):
    """repair.hole_fill.shape_model_fit: atlas through repair_model: a patient 8 % larger than the
    atlas's shapes, with a chin 30 % taller than its body (the atlas's median), cut 30 mm across the
    midline. The fill's mid-sagittal section height is within 1 mm of the intact patient's (measured
    0.50 mm short, the residual's smoothing; 1.01 mm before each shape's residual was scaled by the
    size ratio, here 1.09; the plain loft misses it by 6.8 mm), one closed shell that does not cross
    itself, and the report names the shapes used."""
    from mandible_scaffold.config import DefectSettings, HoleFillSettings, RepairSettings
    from mandible_scaffold.repair.defect import defect_region, pick_loop, section_loops, to_manifold, to_trimesh
    from mandible_scaffold.repair.model import repair_model

    monkeypatch.setattr(sa, "ATLAS_FILE", chin_atlas)
    intact = _chin(0.3, scale=1.08)
    ds = DefectSettings(planes=[dict(point=[16.2, -45.0, 0], normal=[1, 0.35, 0]),
                                dict(point=[-16.2, -45.0, 0], normal=[-1, 0.35, 0])], side="midline")
    region = defect_region(intact, ds, {"point": [0, 0, 0], "normal": [1, 0, 0]})
    cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)
    rs = dict(plane={"point": [0, 0, 0], "normal": [1, 0, 0]})

    def height(mesh):
        c = np.array([0.0, -45.0, 0.0])
        loop = pick_loop(section_loops(mesh, c, np.array([1.0, 0, 0])), c, np.array([1.0, 0, 0]), 30.0)
        return float(np.ptp(loop[:, 2]))

    rep, _, info = repair_model(cut, ds, RepairSettings(hole_fill=HoleFillSettings(method="shape_model",
                                                                                  shape_model_fit="atlas"), **rs))
    loft, _, _ = repair_model(cut, ds, RepairSettings(hole_fill=HoleFillSettings(method="loft"), **rs))
    smr = info["shape_model"]
    assert smr["fit"] == "atlas" and smr["atlas_shapes"] == 6 and smr["atlas_skipped"] == []
    assert smr["crossing_faces"] == 0 and rep.is_volume and len(rep.split(only_watertight=False)) == 1
    true_h, h, loft_h = height(intact), height(rep), height(loft)
    assert true_h - loft_h > 4.0, (true_h, loft_h)
    assert abs(h - true_h) < 1.0, (h, true_h, loft_h)


def test_packaged_atlas_holds_the_shared_clinical_masks():
    """The packaged file: the 14 shared masks (Nikolov et al., CC BY 4.0) of 6 patients, each cut to
    its anterior arch and small enough to ship."""
    shapes = sa.load_atlas(mirrored=False)
    assert len(shapes) == 14 and len({s.patient for s in shapes}) == 6
    assert all(3000 < len(s.mesh.faces) < 9000 for s in shapes)
    assert sa.ATLAS_FILE.stat().st_size < 1_200_000


def test_a_fill_that_cannot_be_built_falls_back_to_the_loft_and_says_so(tmp_path, monkeypatch):
    """No atlas to read (here: a missing file): the case is still repaired, by the loft, with the
    warning hole_fill_fell_back_to_loft naming why, and the report says which fill was used."""
    from mandible_scaffold.config import DefectSettings, RepairSettings
    from mandible_scaffold.repair.defect import defect_region, to_manifold, to_trimesh
    from mandible_scaffold.repair.model import repair_model

    monkeypatch.setattr(sa, "ATLAS_FILE", tmp_path / "missing.npz")
    intact = _chin(0.3)
    ds = DefectSettings(planes=[dict(point=[15.0, -41.6, 0], normal=[1, 0.35, 0]),
                                dict(point=[-15.0, -41.6, 0], normal=[-1, 0.35, 0])], side="midline")
    region = defect_region(intact, ds, PLANE)
    cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)
    rep, _, info = repair_model(cut, ds, RepairSettings(plane=PLANE))      # the default: shape_model, atlas
    assert rep.is_volume and info["hole_fill_method"] == "loft"
    assert "missing.npz" in info["shape_model"]["failed"]
    warn = [w for w in info["plane"]["warnings"] if w["code"] == "hole_fill_fell_back_to_loft"]
    assert len(warn) == 1 and "missing.npz" in warn[0]["message"] and "repair.hole_fill.method: loft" in warn[0]["message"]


def test_atlas_fill_gives_back_a_chin_it_holds_where_the_cut_meets_the_chin_rise(tmp_path, monkeypatch):
    """An atlas holding only the patient's own shape (three copies, and their mirrors) gives back the
    patient's chin: cut 20 mm across the midline, where its symphysis already rises (the stumps' end
    sections, taken ``tol.DEFECT_SECTION_OFFSET_MM`` behind the cuts, are lower than the bone at the
    cuts). The fill's mid-sagittal height is within 0.9 mm of the intact one: measured 0.54 mm short
    (the rest is the residual's smoothing); 1.27 mm short when each shape's residual was made zero at
    its own cuts, throwing that difference away."""
    from mandible_scaffold.config import DefectSettings, HoleFillSettings, RepairSettings
    from mandible_scaffold.repair.defect import defect_region, pick_loop, section_loops, to_manifold, to_trimesh
    from mandible_scaffold.repair.model import repair_model

    intact = _chin(0.4)
    path = tmp_path / "own.npz"
    sa.save_atlas([sa.atlas_shape(intact, PLANE, f"own{k}", f"patient{k}") for k in range(3)], path)
    monkeypatch.setattr(sa, "ATLAS_FILE", path)
    ds = DefectSettings(planes=[dict(point=[10.0, -45.0, 0], normal=[1, 0.2, 0]),
                                dict(point=[-10.0, -45.0, 0], normal=[-1, 0.2, 0])], side="midline")
    region = defect_region(intact, ds, PLANE)
    cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)

    def height(mesh):
        c = np.array([0.0, -45.0, 0.0])
        loop = pick_loop(section_loops(mesh, c, np.array([1.0, 0, 0])), c, np.array([1.0, 0, 0]), 30.0)
        return float(np.ptp(loop[:, 2]))

    rep, _, info = repair_model(cut, ds, RepairSettings(plane=PLANE, hole_fill=HoleFillSettings(
        method="shape_model", shape_model_fit="atlas")))
    assert info["shape_model"]["crossing_faces"] == 0 and rep.is_volume
    assert abs(height(rep) - height(intact)) < 0.9, (height(rep), height(intact))

