"""repair.condyle: with a CT and one stump, the rebuilt condyle bent into the fossa the CT shows (issue #28, 1)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from trimesh.proximity import closest_point

from mandible_scaffold import tolerances as tol
from mandible_scaffold.config import DefectSettings, RepairSettings, SkullSettings, SymmetrySettings
from mandible_scaffold.repair import model
from mandible_scaffold.repair.condyle import check_field, condyle_field
from mandible_scaffold.repair.defect import defect_region, to_manifold, to_trimesh
from mandible_scaffold.repair.model import repair_model, synthetic_mandible
from mandible_scaffold.repair.posture import condyle_centre
from mandible_scaffold.repair.skull import fossa_check

MID = {"point": [0.0, 0.0, 0.0], "normal": [1.0, 0.0, 0.0]}
HALF = dict(point=[20, -38, 0], normal=[1, 0.5, 0])       # a body cut, the left half behind it lost


def _settings(place: bool, lateral: bool = True) -> RepairSettings:
    return RepairSettings(symmetry=SymmetrySettings(n_samples=3000),
                          skull=SkullSettings(place_condyle=place, place_lateral=lateral))


@pytest.fixture(scope="module")
def cut():
    mandible = synthetic_mandible()
    d = DefectSettings(planes=[HALF], side="left")
    region = defect_region(mandible, d, MID)
    return to_trimesh(to_manifold(mandible, "m") - region.manifold), d


def _with_fossa(monkeypatch, offset):
    """The plane as the repair finds it, with a skull record as a CT's fossa match would give: the lost
    (left) condyle expected at the plain reflection of the intact one plus ``offset`` (mm)."""
    found = model._mid_sagittal_plane

    def fake(original, region0, rs, skull=None):
        plane = found(original, region0, rs)
        M = np.asarray(plane["transform"], float)
        c = condyle_centre(original, plane, "right")
        expected = M[:3, :3] @ c + M[:3, 3] + np.asarray(offset, float)
        return {**plane, "skull": {"used": True, "fossa": {"expected_condyle_mm": expected.tolist()}}}

    monkeypatch.setattr(model, "_mid_sagittal_plane", fake)


def _near_cut(mesh, within_mm: float):
    v = np.asarray(mesh.vertices)
    along = (v - np.asarray(HALF["point"], float)) @ (np.asarray(HALF["normal"], float) / np.linalg.norm(HALF["normal"]))
    return v[np.abs(along) < within_mm]


def test_the_field_moves_the_condyle_by_the_offset_and_leaves_the_seam(cut, monkeypatch):
    """A fossa 5 mm from the plane's reflection (up, forward and in): the placed repair's condyle lands
    within 0.3 mm of it, and every repair vertex within 5 mm of the cut (the seam, the stump) lies within
    0.05 mm of the unplaced repair's surface. Measured: condyle residual 1e-14 mm, seam (and every vertex
    within 20 mm of the cut) 0.000 mm, largest gradient 0.11."""
    mesh, d = cut
    offset = np.array([-1.0, -3.0, 4.0])
    _with_fossa(monkeypatch, offset)
    rep0, _, r0 = repair_model(mesh, d, _settings(False))
    rep1, _, r1 = repair_model(mesh, d, _settings(True))
    assert "placement" not in r0["plane"]["skull"]
    pc = r1["plane"]["skull"]["placement"]
    assert pc["applied"], pc.get("reason")
    assert pc["offset_length_mm"] == pytest.approx(np.linalg.norm(offset), abs=0.3)
    assert pc["start_mm"] > 0 and pc["full_mm"] > pc["start_mm"] + tol.SKULL_PLACE_MIN_BEND_MM
    assert pc["max_gradient"] < tol.SKULL_PLACE_MAX_GRADIENT
    plane = r1["plane"]
    c0, c1 = condyle_centre(rep0, plane, "left"), condyle_centre(rep1, plane, "left")
    assert np.linalg.norm((c1 - c0) - offset) < 0.3
    check = fossa_check(plane, rep1, "left")
    assert check["distance_mm"] < 0.3 and check["warnings"] == []
    seam = _near_cut(rep1, 5.0)
    assert len(seam) > 50
    assert closest_point(rep0, seam)[1].max() < 0.05
    assert rep1.is_volume and r1["self_intersecting_faces"] == 0
    assert not any(w["code"] == "repair_condyle_not_placed" for w in plane.get("warnings") or [])
    # place_lateral false (the default): the part along the plane's normal (x here, -1 mm: towards the
    # midline) is left to the plane, the height and depth follow the fossa
    rep2, _, r2 = repair_model(mesh, d, _settings(True, lateral=False))
    pc2 = r2["plane"]["skull"]["placement"]
    assert pc2["applied"] and pc2["offset_lateral_mm"] == pytest.approx(-1.0, abs=0.3)
    c2 = condyle_centre(rep2, r2["plane"], "left")
    assert np.linalg.norm((c2 - c0) - np.array([0.0, -3.0, 4.0])) < 0.3


def test_an_offset_over_the_bound_is_refused_with_a_note(cut, monkeypatch):
    """A fossa 14 mm away (over SKULL_PLACE_MAX_OFFSET_MM = 10): not bent, the repair as without the
    placement, the note repair_condyle_not_placed names the offset."""
    mesh, d = cut
    _with_fossa(monkeypatch, [0.0, -6.0, 12.6])
    rep0, _, _ = repair_model(mesh, d, _settings(False))
    rep1, _, r1 = repair_model(mesh, d, _settings(True))
    pc = r1["plane"]["skull"]["placement"]
    assert not pc["applied"] and pc["offset_length_mm"] > tol.SKULL_PLACE_MAX_OFFSET_MM
    assert "SKULL_PLACE_MAX_OFFSET_MM" in pc["reason"]
    notes = [w for w in r1["plane"]["warnings"] if w["code"] == "repair_condyle_not_placed"]
    assert len(notes) == 1 and not notes[0]["serious"]
    assert f"{pc['offset_length_mm']:.1f} mm from where the fossa puts it" in notes[0]["message"]
    assert np.allclose(np.sort(rep0.vertices, axis=0), np.sort(rep1.vertices, axis=0))


def test_without_a_ct_nothing_changes(cut):
    """No CT (no skull record): place_condyle true or false give the same repair."""
    mesh, d = cut
    rep0, _, r0 = repair_model(mesh, d, _settings(False))
    rep1, _, r1 = repair_model(mesh, d, _settings(True))
    assert "skull" not in r1["plane"] and "condyle_placement" not in r1
    assert len(rep0.vertices) == len(rep1.vertices) and np.allclose(rep0.vertices, rep1.vertices)


def test_field_on_a_bar_is_zero_before_start_and_full_on_the_head():
    """A 100 mm bar along x, cut at x = 0 (the bone in front: x < 0), head at its far end: the field is
    exactly 0 up to ``start`` along the surface, the full offset within the head, and in between rises
    monotonically with x."""
    bar = trimesh.creation.box(extents=[120.0, 8.0, 8.0])
    bar.apply_translation([40.0, 0.0, 0.0])
    v, f = trimesh.remesh.subdivide_to_size(bar.vertices, bar.faces, max_edge=2.0)
    offset = np.array([0.0, 0.0, 5.0])
    head = np.array([98.0, 0.0, 0.0])
    disp, info = condyle_field(v, f, v[:, 0], head, offset, start_mm=20.0)
    assert disp is not None, info.get("reason")
    assert np.abs(disp[v[:, 0] < 19.0]).max() == 0.0
    in_head = np.linalg.norm(v - head, axis=1) < tol.POSTURE_CONDYLE_HEAD_MM
    assert np.allclose(disp[in_head], offset)
    mid = (v[:, 0] > 25) & (v[:, 0] < 90) & (np.abs(v[:, 1]) < 1e-6) & (v[:, 2] > 3.9)
    order = np.argsort(v[mid, 0])
    assert np.all(np.diff(disp[mid][order, 2]) >= -1e-9)
    assert 0 < info["max_gradient"] < 0.3


def test_check_field_bounds():
    assert check_field(4.0, 0.1) is None
    assert "SKULL_PLACE_MAX_OFFSET_MM" in check_field(tol.SKULL_PLACE_MAX_OFFSET_MM + 0.5, 0.1)
    assert "SKULL_PLACE_MAX_GRADIENT" in check_field(4.0, tol.SKULL_PLACE_MAX_GRADIENT + 0.1)


def test_the_report_table_shows_the_placement():
    from mandible_scaffold.report.stump_tables import skull_table

    plane = {"skull": {"used": True, "fossa": {"expected_condyle_mm": [1.0, 2.0, 3.0]},
                       "placement": {"applied": True, "offset_length_mm": 3.2, "start_mm": 25.0, "full_mm": 93.5,
                                     "bounds": {"max_offset_mm": 10.0}}}}
    rows = {r[0]: r for r in skull_table(plane)["rows"]}
    assert rows["condyle bent into the fossa"][1] == "yes"
    assert rows["offset to the fossa's condyle (mm)"][1:] == ["3.2", "≤ 10.0"]
    assert rows["the bend starts / is full at (mm along the surface from the cut)"][1] == "25.0 / 93.5"
    plane["skull"]["placement"] = {"applied": False, "offset_length_mm": 14.0, "reason": "too far",
                                   "bounds": {"max_offset_mm": 10.0}}
    rows = {r[0]: r for r in skull_table(plane)["rows"]}
    assert rows["why not bent"][1] == "too far" and "offset to the fossa's condyle (mm), not applied" in rows
