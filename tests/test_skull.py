"""repair.skull: the skull's glenoid fossae as a source of the mid-sagittal plane (issue #28, 1b)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mandible_scaffold.config import DefectSettings, RepairSettings, SkullSettings
from mandible_scaffold.ct.volume import Volume, affine_from
from mandible_scaffold.repair.skull import fossa_check, fossa_plane, match_fossa, skull_surface
from mandible_scaffold.repair.symmetry import reflection_matrix


def _fossa_cloud(centre, sign, rng):
    """Points (n, 3) and normals of a fossa-like shape around ``centre``: a dome over the condyle, an
    eminence in front (-y), a plate behind (+y) that reaches lower; mirrored in x by ``sign``
    (lateral is +x on the left). Not symmetric in any axis, so a registration is well posed."""
    u, v = np.meshgrid(np.linspace(-20, 20, 41), np.linspace(-20, 20, 41))
    u, v = u.ravel(), v.ravel()
    z = 8.0 + 0.04 * (u ** 2 + v ** 2) - 6.0 * np.exp(-((v + 10) ** 2) / 20) + 0.15 * u
    z += np.where(v > 8, -0.6 * (v - 8), 0.0)
    p = np.c_[sign * u, v, z] + centre
    # normals of the height field z(u, v): (-dz/dx, -dz/dy, 1)
    dzdu = 0.08 * u + 0.15
    dzdv = 0.08 * v + 6.0 * (v + 10) / 10 * np.exp(-((v + 10) ** 2) / 20) + np.where(v > 8, -0.6, 0.0)
    n = np.c_[-sign * dzdu, -dzdv, np.ones_like(u)]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return p + rng.normal(0, 0.2, p.shape), n


def _two_fossae(offset=np.zeros(3)):
    """Both fossae of a head symmetric about x = 0, the right one moved by ``offset`` (mm)."""
    rng = np.random.default_rng(0)
    cl, cr = np.array([50.0, 10.0, 0.0]), np.array([-50.0, 10.0, 0.0]) + offset
    pl, nl = _fossa_cloud(cl, 1.0, rng)
    pr, nr = _fossa_cloud(cr, -1.0, rng)
    return np.vstack([pl, pr]), np.vstack([nl, nr]), cl, cr


def _plane(deg: float, shift: float = 0.0) -> dict:
    """A plane dict: x = shift turned by ``deg`` about the vertical (a bone-left plane that is off)."""
    a = np.radians(deg)
    n = np.array([np.cos(a), np.sin(a), 0.0])
    p = np.array([shift, -40.0, 0.0])
    return {"point": p.tolist(), "normal": n.tolist(), "transform": reflection_matrix(p, n).tolist(), "rms_mm": 0.8}


@pytest.mark.parametrize("deg,shift", [(3.0, 0.0), (-4.0, 2.0), (0.0, 0.0)])
def test_match_fossa_finds_the_other_fossa_from_an_off_plane(deg, shift):
    """The reflected intact fossa registered onto the other side lands the intact condyle (left, 10 mm
    below its dome) where the right condyle is, within 0.5 mm, though the plane is 3-4 deg and 2 mm off
    (which puts its reflection 5-8 mm away)."""
    pts, nrm, cl, cr = _two_fossae()
    plane0 = _plane(deg, shift)
    out = match_fossa(pts, nrm, plane0, cl, SkullSettings())
    assert out["ok"], out.get("reason")
    assert np.linalg.norm(np.asarray(out["expected_condyle_mm"]) - cr) < 0.5
    assert out["shift_mm"] == pytest.approx(np.linalg.norm(np.asarray(out["reflected_condyle_mm"]) - cr), abs=0.5)


def test_match_fossa_refuses_without_skull_bone():
    pts, nrm, cl, cr = _two_fossae()
    left = pts[:, 0] > 0                       # the field of view holds only the intact side's joint
    out = match_fossa(pts[left], nrm[left], _plane(2.0), cl, SkullSettings())
    assert not out["ok"] and "too little skull bone" in out["reason"]


def test_match_fossa_refuses_a_far_fit():
    """The other fossa 30 mm away from the reflection (beyond max_shift_mm = 20): not used."""
    pts, nrm, cl, cr = _two_fossae(offset=np.array([0.0, 0.0, 30.0]))
    out = match_fossa(pts, nrm, _plane(0.0), cl, SkullSettings(max_shift_mm=20.0, template_radius_mm=25.0))
    assert not out["ok"]


def test_fossa_plane_weighs_condyle_against_arch():
    """A tight condyle sigma puts the reflected condyle within 0.5 mm of the expected one; a loose one
    keeps the bone left's plane (its arch) within 0.1 deg."""
    plane0 = _plane(3.0)
    c, f = np.array([50.0, 10.0, 0.0]), np.array([-50.0, 10.0, 0.0])
    arch = np.c_[np.linspace(-30, 30, 200), -40 + 0.02 * np.linspace(-30, 30, 200) ** 2, np.zeros(200)]
    tight = fossa_plane(plane0, c, f, arch, sigma_condyle_mm=0.05, sigma_arch_mm=1.0)
    assert tight["condyle_residual_mm"] < 0.5
    loose = fossa_plane(plane0, c, f, arch, sigma_condyle_mm=1000.0, sigma_arch_mm=1.0)
    ang = np.degrees(np.arccos(min(1.0, abs(loose["normal"] @ np.asarray(plane0["normal"])))))
    assert ang < 0.1


def test_skull_surface_leaves_the_mandible_out():
    """Bone in the CT touching the mandible's box: surface points within clearance_mm of the mandible
    are dropped, those of a separate block above it kept."""
    data = np.full((60, 60, 60), -1000.0, np.float32)
    data[20:40, 20:40, 10:25] = 1200.0          # the "mandible"
    data[20:40, 20:40, 32:40] = 1200.0          # bone above it, 7 voxels (mm) apart
    vol = Volume(data, affine_from([1.0, 1.0, 1.0], [0.0, 0.0, 0.0]))
    mand = trimesh.creation.box(extents=[20, 20, 15])
    mand.apply_translation([29.5, 29.5, 17.0])
    pts, nrm = skull_surface(vol, mand, iso_hu=300.0, clearance_mm=2.5, margin_mm=10.0)
    assert len(pts) > 100 and len(nrm) == len(pts)
    assert pts[:, 2].min() > 27.0                # none of the mandible's own surface


def test_fossa_check_warns_off_the_fossa():
    """The rebuilt condyle (a small mesh far out on the left) over 3 mm below the expected one: warned."""
    head = trimesh.creation.icosphere(radius=4.0)
    head.apply_translation([50.0, 10.0, 0.0])
    plane = {"point": [0.0, 0.0, 0.0], "normal": [1.0, 0.0, 0.0],
             "skull": {"used": True, "fossa": {"expected_condyle_mm": [50.0, 10.0, 6.0]}}}
    out = fossa_check(plane, head, "left")
    assert out["distance_mm"] == pytest.approx(np.linalg.norm(np.asarray(out["rebuilt_condyle_mm"]) - [50, 10, 6]))
    assert out["distance_mm"] > 3.0
    assert [w["code"] for w in out["warnings"]] == ["repair_condyle_off_fossa"]
    plane["skull"]["fossa"]["expected_condyle_mm"] = out["rebuilt_condyle_mm"]
    assert fossa_check(plane, head, "left")["warnings"] == []
    assert fossa_check({"skull": {"used": False}}, head, "left") is None


def test_repair_inputs_give_the_ct_only_with_one():
    from mandible_scaffold.config import load_study
    from mandible_scaffold.workflow.snakemake_glue import Study

    base = {"defect": {"planes": [{"point": [30, 0, 0], "normal": [1, 0, 0]}], "side": "left"}}
    ct = Study(load_study({"case": {"id": "c"}, "input": {"kind": "volume", "path": "ct.nii.gz"}, **base}))
    assert ct.repair_inputs("c") == {"original": "results/c/original.stl", "ct": "results/c/ct.nrrd"}
    mask = Study(load_study({"case": {"id": "m"}, "input": {"kind": "mask", "path": "m.nrrd"}, **base}))
    assert mask.repair_inputs("m") == {"original": "results/m/original.stl"}
    off = Study(load_study({"case": {"id": "o"}, "input": {"kind": "volume", "path": "ct.nii.gz"},
                            "repair": {"skull": {"use": False}}, **base}))
    assert "ct" not in off.repair_inputs("o")


def test_openkbp_half_removed_uses_the_fossa():
    """One real CT (OpenKBP pt_12, 3.9 x 3.9 x 2.5 mm; A. Babier et al., Med Phys 48:5549, 2021; CTs from
    TCIA), the left half of its contour removed in the image, the contour left as the segmentation:
    the skull is used, the fossa fits within 2 mm RMS, and the rebuilt condyle lands within one voxel
    diagonal (6.1 mm) of the contour's, no more than 1.5 mm farther than the bone left's plane puts it
    (the fossa's own scatter on these grids: of the 39 OpenKBP CTs of docs/repair.md the fossae put it
    farther in 9, 7 of them by at most 1.28 mm). Measured with the condyle where it is (the head's whole
    top): fossae 3.2 mm, the bone left's plane (arch and shape model) 1.9 mm; with the old reference
    (a ball round the top vertex) 2.3 and 2.0 mm."""
    import sys
    from pathlib import Path

    from conftest import shared_path

    ct_file = shared_path("openkbp_train", "train-pats_pt_12_ct.nii.gz")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import eval_half_removed as ev

    row = ev.one(str(ct_file), 0, mask_only=True)
    assert row["side"] == "left" and row["mask_skull_used"], row.get("mask_skull_reason")
    assert row["mask_fossa_rms_mm"] < 2.0
    assert row["mask_skull_condyle_mm"] < row["voxel_diagonal_mm"]
    assert row["mask_bone_condyle_mm"] < row["voxel_diagonal_mm"]
    assert row["mask_skull_condyle_mm"] < row["mask_bone_condyle_mm"] + 1.5


def test_repair_model_without_ct_is_unchanged():
    """skull=None (a mask or mesh input) gives the plane without a ``skull`` record."""
    from mandible_scaffold.repair.model import synthetic_mandible, repair_model

    mesh = synthetic_mandible()
    ds = DefectSettings(planes=[{"point": [28.0, -30.0, 0.0], "normal": [0.6, 0.8, 0.0]}], side="left")
    _, _, report = repair_model(mesh, ds, RepairSettings())
    assert "skull" not in report["plane"]


def test_run_repair_reads_the_ct_and_reports_the_skull(tmp_path):
    """The stage with a CT (ct_path) holding no skull near the joints: the plane stays the bone left's,
    plane.json says why under ``skull`` with the note repair_skull_not_used; without a CT no record."""
    import json

    from mandible_scaffold.config import SymmetrySettings
    from mandible_scaffold.ct.volume import save_volume
    from mandible_scaffold.repair.model import synthetic_mandible
    from mandible_scaffold.workflow.pipeline import run_repair

    mesh = synthetic_mandible()
    orig = tmp_path / "original.stl"
    mesh.export(orig)
    lo = mesh.bounds[0] - 40.0
    ct = Volume(np.full((40, 40, 40), -1000, np.int16), affine_from([4.0, 4.0, 4.0], lo.tolist()))
    save_volume(tmp_path / "ct.nrrd", ct)
    ds = DefectSettings(planes=[{"point": [28.0, -30.0, 0.0], "normal": [0.6, 0.8, 0.0]}], side="left")
    rs = RepairSettings(symmetry=SymmetrySettings(n_samples=3000))
    out = {}
    for name, ct_path in (("ct", tmp_path / "ct.nrrd"), ("none", None)):
        d = tmp_path / name
        d.mkdir()
        run_repair(ds, rs, orig, d / "repair.stl", d / "mirror.stl", d / "plane.json", d / "qa.json", ct_path=ct_path)
        out[name] = json.loads((d / "plane.json").read_text())
    assert out["ct"]["skull"]["used"] is False and "too little skull bone" in out["ct"]["skull"]["reason"]
    assert "repair_skull_not_used" in [w["code"] for w in out["ct"]["warnings"]]
    assert out["ct"]["normal"] == out["none"]["normal"]
    assert "skull" not in out["none"]


def test_report_table_of_the_skull():
    from mandible_scaffold.report.stump_tables import stump_tables

    plane = {"skull": {"used": True, "fossa": {"intact_condyle_mm": [1, 2, 3], "reflected_condyle_mm": [4, 5, 6],
                                               "expected_condyle_mm": [4, 5, 8], "shift_mm": 2.0, "rms_mm": 1.1},
                       "candidate": {"angle_to_bone_plane_deg": 1.2},
                       "fossa_check": {"distance_mm": 0.7, "bound_mm": 3.0}}}
    table = stump_tables(plane, None)["skull"]
    flat = [" ".join(r) for r in table["rows"]]
    assert any("0.7" in r and "3.0" in r for r in flat) and any("[4.0, 5.0, 8.0]" in r for r in flat)
    assert "skull" not in stump_tables({"posture": None}, None)


def test_bounded_fossa_plane_keeps_the_mirror_on_the_stump():
    """A fossa far from the reflection (12 mm) pulls a plane with a tight condyle sigma across the cut;
    the bound loosens the sigma until the mirror's bone at the cut moves at most 4 mm."""
    from mandible_scaffold import tolerances as tol
    from mandible_scaffold.repair.skull import bounded_fossa_plane

    plane0 = _plane(0.0)
    c, f = np.array([50.0, 10.0, 0.0]), np.array([-50.0, 22.0, 0.0])
    arch = np.c_[np.linspace(-30, 30, 200), -40 + 0.02 * np.linspace(-30, 30, 200) ** 2, np.zeros(200)]
    cut = np.array([-20.0, -32.0, 0.0])
    free = bounded_fossa_plane(plane0, c, f, arch, 0.1, 1.0, cut_point=None)
    bound = bounded_fossa_plane(plane0, c, f, arch, 0.1, 1.0, cut_point=cut)
    assert free["condyle_residual_mm"] < 1.0 and free["cut_shift_mm"] is None
    assert bound["cut_shift_mm"] <= tol.SKULL_MAX_CUT_SHIFT_MM and bound["sigma_condyle_mm"] > 0.1
    assert bound["condyle_residual_mm"] < 12.0
