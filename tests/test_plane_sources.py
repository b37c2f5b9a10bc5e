"""Plane sources for one-stump defects (repair.plane_sources, issue 28): the combination by spreads,
the disagreement warning, the shape model's plane on a real half cut."""

import numpy as np
import pytest

from mandible_scaffold.errors import InputError
from mandible_scaffold.repair import plane_sources as ps


def _rot_z(n, deg):
    a = np.radians(deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return (R @ np.asarray(n, float)).tolist()


def _cand(source, deg=0.0, x=0.0, sd=1.0, smm=1.0):
    return {"source": source, "point": [x, 0.0, 0.0], "normal": _rot_z([1.0, 0.0, 0.0], deg),
            "sigma_deg": sd, "sigma_mm": smm}


def test_equal_spreads_give_the_bisecting_plane_and_agree():
    out = ps.combine_planes([_cand("a", 2.0, 1.0), _cand("b", -2.0, -1.0)], at=[0.0, 0.0, 0.0])
    n = np.asarray(out["normal"])
    assert np.degrees(np.arccos(n @ [1.0, 0.0, 0.0])) < 1e-6
    assert abs(ps.plane_offset(out["point"], n, [0.0, 0.0, 0.0])) < 1e-6
    (pair,) = out["agreement"]
    assert abs(pair["angle_deg"] - 4.0) < 1e-6 and abs(pair["offset_mm"] - 2.0) < 0.01
    assert not out["disagrees"] and ps.disagreement_warning(out) is None
    # a pure reflection across the combined plane
    T = np.asarray(out["transform"])
    assert np.allclose(T[:3, :3], np.diag([-1.0, 1.0, 1.0]), atol=1e-9)


def test_weights_follow_the_inverse_variances():
    # sigma 1 against 3: weights 0.9 and 0.1 -> the normal 0.9 * 0 + 0.1 * 5 deg (small angles), offset 0.1 * 4 mm
    out = ps.combine_planes([_cand("sure", 0.0, 0.0, 1.0, 1.0), _cand("vague", 5.0, 4.0, 3.0, 3.0)],
                            at=[0.0, 0.0, 0.0])
    ang = np.degrees(np.arctan2(out["normal"][1], out["normal"][0]))
    assert abs(ang - 0.5) < 0.01
    assert abs(ps.plane_offset(out["point"], out["normal"], [0.0, 0.0, 0.0]) + 0.4) < 0.01
    w = {s["source"]: s["weight_normal"] for s in out["sources"]}
    assert abs(w["sure"] - 0.9) < 1e-9 and abs(w["vague"] - 0.1) < 1e-9


def test_disagreement_beyond_the_bound_is_a_serious_warning_naming_both():
    pts = np.array([[40.0, 10.0, 20.0], [45.0, 30.0, 40.0]])
    out = ps.combine_planes([_cand("arch", 0.0, 0.0, 1.0, 1.0), _cand("shape_model", 6.0, 0.0, 1.0, 1.0)],
                            at=[0.0, 0.0, 0.0], points=pts, bound_sigmas=3.0)
    (pair,) = out["agreement"]
    assert abs(pair["bound_deg"] - 3.0 * np.sqrt(2.0)) < 1e-9 and pair["disagrees"]
    assert pair["placement_mm"] > 5.0
    w = ps.disagreement_warning(out)
    assert w["code"] == "repair_plane_sources_disagree" and w["serious"]
    assert "arch and shape_model" in w["message"] and "6.0 deg" in w["message"]
    # within the bound: no warning
    ok = ps.combine_planes([_cand("arch", 0.0), _cand("shape_model", 4.0)], bound_sigmas=3.0)
    assert not ok["disagrees"]


def test_a_source_without_a_spread_is_refused():
    bad = _cand("skull")
    bad.pop("sigma_deg")
    with pytest.raises(InputError, match="skull.*sigma_deg"):
        ps.combine_planes([_cand("arch"), bad])
    with pytest.raises(InputError, match="no plane sources"):
        ps.combine_planes([])


def _real_half(name, sign):
    """A shared mask (Nikolov et al., CC BY 4.0) with the half behind a body cut 25 mm of arch from the
    symphysis cut away, as benchmarks/eval_repair.py cuts it; (ev, intact, plane0, cut, region0)."""
    from conftest import benchmark_module, shared_path

    from mandible_scaffold.config import DefectSettings
    from mandible_scaffold.repair.defect import build_region, defect_region, to_manifold, to_trimesh

    ev = benchmark_module("eval_repair")
    intact = ev.mask_mesh(shared_path("mandible_masks", f"validation_{name}.nrrd"))
    plane0 = ev.find_symmetry_plane(intact)
    ds = DefectSettings(**ev.defects_for(intact, plane0, sign)["half"])
    cut = to_trimesh(to_manifold(intact, "intact") - defect_region(intact, ds, plane0).manifold)
    return ev, intact, plane0, cut, build_region(cut, ds, None)


def test_real_half_cut_gets_both_sources_and_a_combined_plane_near_the_intact_one():
    """radiographer 0522c0519, left half cut: the arch plane and the shape model's (the packaged
    model, which holds this patient: leave-one-patient-out, eval_stump_plane.py measured arch 1.59 deg,
    shape model 2.96 deg off the intact plane on this cut) combined within 2 deg of the intact
    mandible's plane, agreeing, with both sources in the report."""
    from mandible_scaffold.config import SymmetrySettings
    from mandible_scaffold.repair.symmetry import find_symmetry_plane

    ev, intact, plane0, cut, region0 = _real_half("radiographer_0522c0519", 1)
    arch = find_symmetry_plane(cut, exclude=region0)
    out = ps.one_stump_plane(cut, region0, arch, SymmetrySettings())
    assert out["stump_kind"] == "half"
    assert [s["source"] for s in out["sources"]] == ["arch", "shape_model"]
    assert ev.plane_angle_deg(out["normal"], plane0["normal"]) < 2.0
    assert not out["disagrees"] and not any(w["code"] == "repair_plane_sources_disagree"
                                            for w in out.get("warnings") or [])
    # off: the arch's plane alone, said so
    off = ps.one_stump_plane(cut, region0, arch, SymmetrySettings(shape_model="off"))
    assert off["normal"] == arch["normal"] and "not used" in off["sources"][0]["note"]


def test_real_half_cut_with_a_wrong_arch_plane_raises_the_disagreement():
    """The same cut with the arch plane turned 15 deg about the vertical (a plane that slid along the
    arch): the shape model, started from it and from its own default, stays near the midline, and
    the two differ beyond the bound (3 x their combined spread, 9-11 deg for a half): the serious
    warning names both sources."""
    from mandible_scaffold.config import SymmetrySettings
    from mandible_scaffold.repair.symmetry import find_symmetry_plane

    ev, intact, plane0, cut, region0 = _real_half("radiographer_0522c0519", 1)
    arch = dict(find_symmetry_plane(cut, exclude=region0))
    arch["normal"] = _rot_z(arch["normal"], 15.0)
    out = ps.one_stump_plane(cut, region0, arch, SymmetrySettings())
    sm_src = out["sources"][1]
    assert ev.plane_angle_deg(sm_src["normal"], plane0["normal"]) < 6.0
    (w,) = [w for w in out["warnings"] if w["code"] == "repair_plane_sources_disagree"]
    assert w["serious"] and "arch and shape_model" in w["message"]


def test_a_failed_shape_model_fit_is_a_warning_not_only_a_note(monkeypatch):
    """A half cut asks the shape model for the plane (auto); when its fit fails the plane is the arch's
    and the user is told so by a coded warning, not only by a note in plane.json's sources."""
    from types import SimpleNamespace

    from mandible_scaffold.config import SymmetrySettings
    from mandible_scaffold.errors import QAError
    from mandible_scaffold.repair import plane_sources as ps

    def fail(*args, **kwargs):
        raise QAError("shape model fit: 12 % of the model's points paired (too little bone)")

    monkeypatch.setattr(ps, "shape_model_plane", fail)
    monkeypatch.setattr(ps, "stump_kind", lambda region, plane: "half")
    arch = {"point": [0.0, 0.0, 0.0], "normal": [1.0, 0.0, 0.0], "transform": np.diag([-1.0, 1, 1, 1]).tolist(),
            "method": "symmetry fit", "jackknife_deg": 0.5}
    out = ps.one_stump_plane(None, SimpleNamespace(), arch, SymmetrySettings())
    assert out["normal"] == arch["normal"] and "failed" in out["sources"][0]["note"]
    (w,) = out["warnings"]
    assert w["code"] == "repair_plane_shape_model_failed" and not w["serious"] and "too little bone" in w["message"]
    off = ps.one_stump_plane(None, SimpleNamespace(), arch, SymmetrySettings(shape_model="off"))
    assert not off.get("warnings")                 # not asked for: nothing to warn of
