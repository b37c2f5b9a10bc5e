"""Repair model: mirror substitution (Positions 1, 2) and hole filling across the midline (3)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from trimesh.proximity import closest_point

from mandible_scaffold.repair.defect import defect_region, to_manifold, to_trimesh
from mandible_scaffold.errors import ConfigError, InputError, QAError
from mandible_scaffold.repair.model import repair_model, synthetic_mandible
from mandible_scaffold.config import DefectSettings, HoleFillSettings, RepairSettings, SymmetrySettings
from mandible_scaffold import tolerances as tol

FAST = RepairSettings(symmetry=SymmetrySettings(n_samples=3000))
MID = {"point": [0.0, 0.0, 0.0], "normal": [1.0, 0.0, 0.0]}


@pytest.fixture(scope="module")
def mandible():
    return synthetic_mandible()


def _cut(mesh, d):
    region = defect_region(mesh, d, MID)
    return to_trimesh(to_manifold(mesh, "m") - region.manifold), region


def _distances_in_region(rep, intact, region, n=1500):
    p, _ = trimesh.sample.sample_surface(rep, 40000, seed=1)
    a = p[region.contains(p)][:n]
    q, _ = trimesh.sample.sample_surface(intact, 40000, seed=2)
    b = q[region.contains(q)][:n]
    return np.r_[closest_point(intact, a)[1], closest_point(rep, b)[1]]


def _region_volume(mesh, region):
    return (to_manifold(mesh, "m") ^ region.manifold).volume()


def test_mirror_repair_lateral(mandible):
    d = DefectSettings(planes=[dict(point=[20, -38, 0], normal=[1, 0.5, 0]),
                               dict(point=[38, -14, 0], normal=[1, 0.3, 0])], side="left")
    cut, region = _cut(mandible, d)
    rep, mirror, report = repair_model(cut, d, FAST)
    assert report["position"] == 1 and report["method"] == "mirror"
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1
    assert mirror.is_volume
    dist = _distances_in_region(rep, mandible, region)
    assert dist.mean() < 0.1 and np.percentile(dist, 95) < 0.3     # exact symmetry: the mirror is the truth
    assert abs(_region_volume(rep, region) / _region_volume(mandible, region) - 1) < 0.01
    assert abs(rep.volume / mandible.volume - 1) < 0.01
    assert report["plane"]["inlier_fraction"] > 0.9


def test_right_side_and_given_plane(mandible):
    d = DefectSettings(planes=[dict(point=[-20, -38, 0], normal=[-1, 0.5, 0]),
                               dict(point=[-38, -14, 0], normal=[-1, 0.3, 0])])
    cut, region = _cut(mandible, d)
    rs = RepairSettings(plane={"point": [0, 0, 0], "normal": [-1, 0, 0]}, local_registration_mm=0)
    rep, _, report = repair_model(cut, d, rs)
    assert report["position"] == 2 and report["side"] == "right" and report["plane"]["method"] == "given: point and normal (LPS)"
    assert report["plane"]["normal"] == [1.0, 0.0, 0.0]
    assert _distances_in_region(rep, mandible, region).mean() < 0.1


def test_hole_fill_midline(mandible):
    d = DefectSettings(planes=[dict(point=[15, -41.6, 0], normal=[1, 0.35, 0]),
                               dict(point=[-15, -41.6, 0], normal=[-1, 0.35, 0])])
    cut, region = _cut(mandible, d)
    assert len(cut.split()) == 2
    # the loft rebuilds this tube, which has no chin, closely; the default fill adds the clinical
    # atlas's median chin to it, which this tube lacks (measured 0.55 / 1.60 mm mean / p95 in the region)
    loft, _, _ = repair_model(cut, d, RepairSettings(symmetry=FAST.symmetry, hole_fill=HoleFillSettings(method="loft")))
    dist = _distances_in_region(loft, mandible, region)
    assert dist.mean() < 0.5 and np.percentile(dist, 95) < 1.5
    rep, _, report = repair_model(cut, d, FAST)
    assert report["position"] == 3 and report["method"] == "hole_fill"
    assert report["shape_model"]["fit"] == "atlas" and report["shape_model"]["cut_face_used"] == [True, True]
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1
    dist = _distances_in_region(rep, mandible, region)
    assert dist.mean() < 0.7 and np.percentile(dist, 95) < 2.0
    assert abs(_region_volume(rep, region) / _region_volume(mandible, region) - 1) < 0.08
    # the symmetric cuts of a symmetric model: each stump is the other's mirror image
    compared = report["warp"]["section_compare"]
    assert len(compared) == 2 and all(c["mean_mm"] < 0.3 for c in compared)
    assert report["plane"]["uncertainty"]["section_difference_mm"] < 0.3


def test_midline_stumps_that_differ_raise_the_predicted_error(mandible):
    # the same midline gap; one stump's lower border dips 2 mm towards its cut (the other has none):
    # the loft still bridges it, and the two stumps' difference shows in the predicted error
    d = DefectSettings(planes=[dict(point=[15, -41.6, 0], normal=[1, 0.35, 0]),
                               dict(point=[-15, -41.6, 0], normal=[-1, 0.35, 0])])
    sec0 = defect_region(mandible, d, MID).sections[0]
    asym = mandible.copy()
    v = asym.vertices
    along = (v - sec0.point) @ sec0.normal
    ramp = np.clip((along + 10) / 10, 0, 1) * (along <= 0)
    asym.vertices[:, 2] -= 2.0 * (3 * ramp ** 2 - 2 * ramp ** 3) * (v[:, 0] > 0) * np.clip((-v[:, 2] - 2.0) / 6.0, 0, 1)
    rs = RepairSettings(plane=MID, symmetry=SymmetrySettings(n_samples=3000))
    _, _, sym = repair_model(_cut(mandible, d)[0], d, rs)
    _, _, dip = repair_model(_cut(asym, d)[0], d, rs)
    a, b = (r["plane"]["uncertainty"] for r in (sym, dip))
    assert b["section_difference_mm"] > a["section_difference_mm"] + 0.2
    assert b["predicted_error_mm"] > a["predicted_error_mm"] + 0.2


def test_hole_fill_uses_the_mirror_where_it_can(mandible):
    # asymmetric midline defect: 25 mm to the left, 10 mm to the right
    d = DefectSettings(planes=[dict(point=[25, -34.5, 0], normal=[1, 0.6, 0]),
                               dict(point=[-10, -44.6, 0], normal=[-1, 0.2, 0])])
    cut, region = _cut(mandible, d)
    rep, _, report = repair_model(cut, d, FAST)
    covered = [g for g in report["gap_planes"] if g["mirror_covered"]]
    assert len(covered) == 1 and covered[0]["mirror_depth_mm"] > 10
    assert report["mirror_cover_volume_mm3"] > 1000
    assert covered[0]["mirror_step_mm"] < 0.5        # a symmetric mandible: the cover meets its stump
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1
    assert _distances_in_region(rep, mandible, region).mean() < 0.5


def _seam_step(mesh, p, n, half=0.5):
    """The largest distance between a mesh's sections ``half`` mm either side of a cut (mm)."""
    from mandible_scaffold.repair.defect import loop_gaps, pick_loop, section_loops

    p, n = np.asarray(p, float), np.asarray(n, float) / np.linalg.norm(n)
    a, b = (pick_loop(section_loops(mesh, p + o * n, n), p, n, 10.0) for o in (-half, half))
    a, b = (lp - np.outer((lp - p) @ n, n) for lp in (a, b))
    return max(loop_gaps(a, b).max(), loop_gaps(b, a).max())


def test_hole_fill_drops_a_cover_that_steps_at_its_stump(mandible):
    """An asymmetric patient (the right half 4 mm lower, smoothly from the midline) with the gap of
    the test above: the mirror's cover of the left part of the gap is the right side's lower bone, so
    it meets the left stump with a 1.95 mm step (largest distance between the sections). The cover is
    dropped and the fill starts from the stump's own section: the step there stays under 1 mm
    (measured 0.31 mm; the old rule kept the cover: 1.93 mm)."""
    asym = mandible.copy()
    h = np.clip(-asym.vertices[:, 0] / 20.0, 0, 1)
    asym.vertices[:, 2] -= 4.0 * (3 * h ** 2 - 2 * h ** 3)
    d = DefectSettings(planes=[dict(point=[25, -34.5, 0], normal=[1, 0.6, 0]),
                               dict(point=[-10, -44.6, 0], normal=[-1, 0.2, 0])])
    cut, region = _cut(asym, d)
    rep, _, report = repair_model(cut, d, RepairSettings(plane=MID, symmetry=SymmetrySettings(n_samples=3000)))
    left = report["gap_planes"][0]
    assert not any(g["mirror_covered"] for g in report["gap_planes"])
    assert left["mirror_depth_mm"] > 10 and left["mirror_step_mm"] > tol.REPAIR_MIRROR_COVER_MAX_STEP_MM
    assert "mirror_cover_volume_mm3" not in report
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1
    sec = region.sections[0]
    assert _seam_step(rep, sec.point, sec.normal) < 1.0


def test_hole_fill_drops_a_mirror_sliver(mandible):
    # 15 mm left, 12 mm right: the left cut's reflection lies ~3 mm inside the gap, within what a
    # plane off by its trusted spread would give; the loft starts from both stumps' own sections
    d = DefectSettings(planes=[dict(point=[15, -41.6, 0], normal=[1, 0.35, 0]),
                               dict(point=[-12, -44.0, 0], normal=[-1, 0.25, 0])])
    cut, region = _cut(mandible, d)
    rep, _, report = repair_model(cut, d, FAST)
    depths = [g["mirror_depth_mm"] for g in report["gap_planes"]]
    assert not any(g["mirror_covered"] for g in report["gap_planes"])
    assert 1.0 < max(depths) < tol.REPAIR_MIRROR_COVER_MIN_DEPTH_MM     # a sliver the old 2 mm rule took
    assert "mirror_cover_volume_mm3" not in report
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1
    assert _distances_in_region(rep, mandible, region).mean() < 0.6


def test_mirror_forced_across_midline_is_an_error(mandible):
    d = DefectSettings(planes=[dict(point=[15, -41.6, 0], normal=[1, 0.35, 0]),
                               dict(point=[-15, -41.6, 0], normal=[-1, 0.35, 0])])
    cut, _ = _cut(mandible, d)
    with pytest.raises(QAError, match="mirror"):
        repair_model(cut, d, RepairSettings(method="mirror", symmetry=SymmetrySettings(n_samples=3000)))


def test_low_confidence_plane_stops_the_repair(mandible):
    d = DefectSettings(planes=[dict(point=[20, -38, 0], normal=[1, 0.5, 0]),
                               dict(point=[38, -14, 0], normal=[1, 0.3, 0])])
    cut, _ = _cut(mandible, d)
    rs = RepairSettings(symmetry=SymmetrySettings(n_samples=3000, min_inlier_fraction=0.999,
                                                  inlier_distance_mm=0.001))
    with pytest.raises(QAError, match="repair.symmetry.min_inlier_fraction"):
        repair_model(cut, d, rs)


def test_open_mesh_refused(mandible):
    d = DefectSettings(planes=[dict(point=[20, -38, 0], normal=[1, 0.5, 0]),
                               dict(point=[38, -14, 0], normal=[1, 0.3, 0])])
    open_mesh = mandible.copy()
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) > 10)
    with pytest.raises(InputError, match="not a closed"):
        repair_model(open_mesh, d, FAST)


# --------------------------------------------------------------------------- phantom (exact truth)

PHANTOM_GRID = dict(shape=(160, 160, 70), pixel_spacing_mm=1.25, slice_spacing_mm=1.6)


def test_phantom_lateral_defect_from_labels():
    """Left 40 mm segmental defect of the phantom, meshed from its labels (two shells: the main
    part and the separated ramus stump), repaired with the truth resection planes and the
    automatic mid-sagittal plane, compared with the intact phantom mandible.

    Measured on this 1.25 x 1.25 x 1.6 mm grid: mean 0.03 mm, HD95 0.1 mm, plane 0.002 deg;
    bounds: mean 0.15 mm, HD95 0.5 mm, plane 0.5 deg, region volume 2 %.
    """
    from mandible_scaffold.config import PhantomDefect, PhantomSettings
    from mandible_scaffold.ct.phantom import LOWER_TEETH, MANDIBLE, make_phantom
    from mandible_scaffold.segmentation.surface import mask_to_mesh

    ph = make_phantom(PhantomSettings(defect=PhantomDefect(side="left", length_mm=40), metal=False,
                                      **PHANTOM_GRID))
    lab = ph.labels.data
    bone = ((lab == MANDIBLE) | (lab == LOWER_TEETH)) & ~ph.defect_mask.data
    cut = mask_to_mesh(ph.labels.with_data(bone))
    intact = mask_to_mesh(ph.intact_mandible)
    assert len(cut.split(only_watertight=False)) == 2          # main part + separated ramus stump
    planes = [dict(point=p["point"], normal=p["normal"]) for p in ph.truth["defect"]["resection_planes"]]
    d = DefectSettings(planes=planes, side="left")
    rep, _, report = repair_model(cut, d, RepairSettings())
    assert report["position"] == 1 and report["method"] == "mirror"
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1   # the stump is reattached
    truth_n = np.asarray(ph.truth["mid_sagittal_plane"]["normal"])
    angle = np.degrees(np.arccos(min(1.0, abs(np.dot(report["plane"]["normal"], truth_n)))))
    assert angle < 0.5
    region = defect_region(intact, d, ph.truth["mid_sagittal_plane"])
    dist = _distances_in_region(rep, intact, region)
    assert dist.mean() < 0.15 and np.percentile(dist, 95) < 0.5
    assert abs(_region_volume(rep, region) / _region_volume(intact, region) - 1) < 0.02


# --------------------------------------------------------------------------- one stump


def _condyle(mesh, sign):
    """Centre of the surface within 6 mm of the condyle's top on one side (sign +1 left, -1 right),
    LPS mm; from area-weighted samples, so two triangulations of one surface agree."""
    p, _ = trimesh.sample.sample_surface(mesh, 200_000, seed=0)
    p = p[sign * p[:, 0] > 20]
    top = p[np.argmax(p[:, 2])]
    return p[np.linalg.norm(p - top, axis=1) < 6].mean(axis=0)


def _lower_border_step(rep, ref, p, n):
    """Change of the lower border's height over 3 mm either side of the cut, repair minus reference."""
    from mandible_scaffold.repair.defect import section_loops

    def low(mesh, off):
        loops = section_loops(mesh, np.asarray(p) + off * np.asarray(n), n)
        lp = min(loops, key=lambda lp: np.linalg.norm(lp.mean(axis=0) - p))
        return float(lp[:, 2].min())
    return abs((low(rep, 3) - low(rep, -3)) - (low(ref, 3) - low(ref, -3)))


HALF = dict(point=[20, -38, 0], normal=[1, 0.5, 0])


@pytest.mark.parametrize("plane", [HALF, dict(point=[48, 18, 30], normal=[0, 0, 1])], ids=["half", "ramus"])
def test_one_stump_defect_is_mirrored_with_condyle_in_its_joint(mandible, plane):
    d = DefectSettings(planes=[plane], side="left")
    cut, region = _cut(mandible, d)
    assert region.kind == "one_stump" and len(cut.split()) == 1
    # With half the jaw gone the plane rests on the arch left, and 3000 samples (FAST) or the
    # default 6000 leave it up to 1 deg off on some draws even on this exactly symmetric jaw
    # (1 of 8 seeds at 6000; 0.008 deg at most over 4 seeds with 12000): 1.8 mm at the condyle.
    # The arch's plane alone: the shape model's plane (repair.plane_sources) is a mandible's, and this
    # exactly symmetric tube is none (combined, its condyle lands 3.5 mm off); it is tested on real
    # masks in test_plane_sources.py.
    rs = RepairSettings(symmetry=SymmetrySettings(n_samples=12000, shape_model="off"))
    rep, _, report = repair_model(cut, d, rs)
    assert report["position"] == 1 and report["method"] == "mirror"
    assert report["local_registration"] == "not used (one stump)"
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1
    # exact symmetry: the rebuilt condyle is the reflected healthy one, the rebuilt half the truth
    right = _condyle(mandible, -1) * [-1, 1, 1]
    assert np.linalg.norm(_condyle(rep, 1) - right) < 1.0
    dist = _distances_in_region(rep, mandible, region)
    assert dist.mean() < 0.2 and np.percentile(dist, 95) < 0.6


def test_one_stump_warp_closes_the_seam_and_keeps_the_condyle(mandible):
    # an asymmetric patient: the right half sits 2 mm lower than the left (smoothly from the midline)
    asym = mandible.copy()
    x = asym.vertices[:, 0]
    h = np.clip(-x / 20.0, 0, 1)
    asym.vertices[:, 2] -= 2.0 * (3 * h ** 2 - 2 * h ** 3)
    d = DefectSettings(planes=[HALF], side="left")
    cut, region = _cut(asym, d)
    rep, _, report = repair_model(cut, d, FAST)
    sec = region.sections[0]
    # measured: step 0.42 mm, stump fit 0.58 mm at the cut, condyle 0.16 mm from the plain reflection
    assert _lower_border_step(rep, asym, sec.point, sec.normal) < 1.0
    assert report["warp"]["stumps"][0]["shift_at_cut_mm"] > 0.2
    M = np.asarray(report["plane"]["transform"])     # the plain reflection of the healthy condyle
    plain = M[:3, :3] @ _condyle(asym, -1) + M[:3, 3]
    assert np.linalg.norm(_condyle(rep, 1) - plain) < 2.0


def test_one_stump_refuses_hole_filling(mandible):
    d = DefectSettings(planes=[HALF], side="left")
    cut, _ = _cut(mandible, d)
    with pytest.raises(ConfigError, match="one-stump defect"):
        repair_model(cut, d, RepairSettings(method="hole_fill", symmetry=SymmetrySettings(n_samples=3000)))


def _lower_border(mesh, p, n, off):
    from mandible_scaffold.repair.defect import section_loops

    loops = section_loops(mesh, np.asarray(p) + off * np.asarray(n), n)
    return float(min(loops, key=lambda lp: np.linalg.norm(lp.mean(axis=0) - p))[:, 2].min())


def test_one_stump_section_morph_follows_a_local_difference_at_the_cut(mandible, monkeypatch):
    # the defect side's lower border dips 2 mm towards the cut (a local difference of the two
    # sides that no rigid fit of the stump follows); the healthy side has none. The plane is given
    # (exact), so only the seam is tested.
    import mandible_scaffold.tolerances as tol

    asym = mandible.copy()
    v = asym.vertices
    sec0 = defect_region(mandible, DefectSettings(planes=[HALF], side="left"), MID).sections[0]
    along = (v - sec0.point) @ sec0.normal
    ramp = np.where(along <= 0, np.clip((along + 10) / 10, 0, 1), np.clip(1 - along / 3, 0, 1))
    ramp = 3 * ramp ** 2 - 2 * ramp ** 3
    asym.vertices[:, 2] -= 2.0 * ramp * (v[:, 0] > 0) * np.clip((-v[:, 2] - 2.0) / 6.0, 0, 1)
    d = DefectSettings(planes=[HALF], side="left")
    cut, region = _cut(asym, d)
    sec = region.sections[0]
    rs = RepairSettings(plane=MID, symmetry=SymmetrySettings(n_samples=3000))

    def jump(rep):   # the repair's own lower border 1 mm either side of the cut
        return abs(_lower_border(rep, sec.point, sec.normal, 1.0) - _lower_border(rep, sec.point, sec.normal, -1.0))

    rep, _, report = repair_model(cut, d, rs)
    assert report["warp"]["section_morph"]["applied"]
    M = np.asarray(report["plane"]["transform"])
    plain = M[:3, :3] @ _condyle(asym, -1) + M[:3, 3]
    assert np.linalg.norm(_condyle(rep, 1) - plain) < 0.5       # the far end is not moved
    # the same without the morph (its plausibility bound at zero): the rigid stump fit alone
    monkeypatch.setattr(tol, "REPAIR_SECTION_MORPH_MAX_SHARE", 0.0)
    rep0, _, report0 = repair_model(cut, d, rs)
    assert not report0["warp"]["section_morph"]["applied"]
    print(jump(rep), jump(rep0))
    assert jump(rep) < 0.4 and jump(rep0) > jump(rep) + 0.4


def test_two_stump_section_morph_closes_both_seams(mandible, monkeypatch):
    # a lateral defect whose anterior stump's lower border dips 2 mm towards the cut (the healthy
    # side has no dip); the rigid re-fit on both stumps cannot follow it, the morph at each cut does
    import mandible_scaffold.tolerances as tol

    d = DefectSettings(planes=[dict(point=[20, -38, 0], normal=[1, 0.5, 0]),
                               dict(point=[38, -14, 0], normal=[1, 0.3, 0])], side="left")
    sec0 = defect_region(mandible, d, MID).sections[0]
    asym = mandible.copy()
    v = asym.vertices
    along = (v - sec0.point) @ sec0.normal
    ramp = np.where(along <= 0, np.clip((along + 10) / 10, 0, 1), np.clip(1 - along / 3, 0, 1))
    ramp = 3 * ramp ** 2 - 2 * ramp ** 3
    asym.vertices[:, 2] -= 2.0 * ramp * (v[:, 0] > 0) * np.clip((-v[:, 2] - 2.0) / 6.0, 0, 1)
    cut, region = _cut(asym, d)
    sec = region.sections[0]
    rs = RepairSettings(plane=MID, local_registration_mm=0, symmetry=SymmetrySettings(n_samples=3000))

    def jump(rep):
        return abs(_lower_border(rep, sec.point, sec.normal, 1.0) - _lower_border(rep, sec.point, sec.normal, -1.0))

    rep, _, report = repair_model(cut, d, rs)
    assert report["warp"]["section_morph"]["applied"]
    # the sides differ at the dipped cut only: the difference counts into the predicted error
    unc = report["plane"]["uncertainty"]
    diffs = [c["mean_mm"] for c in report["warp"]["section_morph"]["sections"]]
    assert diffs[0] > 0.1 > diffs[1]
    assert unc["section_difference_mm"] == pytest.approx(np.mean(diffs))
    assert unc["predicted_error_mm"] >= unc["section_difference_mm"]
    monkeypatch.setattr(tol, "REPAIR_SECTION_MORPH_MAX_SHARE", 0.0)
    rep0, _, report0 = repair_model(cut, d, rs)
    assert not report0["warp"]["section_morph"]["applied"]
    # a refused morph still measured the difference
    assert report0["plane"]["uncertainty"]["section_difference_mm"] == pytest.approx(unc["section_difference_mm"], rel=0.2)
    print(jump(rep), jump(rep0))
    assert jump(rep) < 0.4 and jump(rep0) > jump(rep) + 0.4
    # the substitute away from the dipped cut is the exact mirror (the morph fades out)
    dist = _distances_in_region(rep, mandible, region)
    assert np.median(dist) < 0.2


def test_uncertainty_of_an_exactly_symmetric_one_stump_repair_is_small(mandible):
    d = DefectSettings(planes=[HALF], side="left")
    cut, _ = _cut(mandible, d)
    _, _, report = repair_model(cut, d, FAST)
    unc = report["plane"]["uncertainty"]
    assert unc["plane_spread_p95_mm"] < 1.0 and unc["predicted_error_mm"] < 1.0
    assert unc["section_difference_mm"] is not None and unc["section_difference_mm"] < 0.3
    assert not [w for w in report["plane"].get("warnings", []) if w["code"] == "repair_plane_uncertain"]


# --------------------------------------------------------------------------- real masks, one stump


def _eval_module():
    from conftest import benchmark_module

    return benchmark_module("eval_repair")


def _real_half(name, sign):
    """A shared mask (Nikolov et al., CC BY 4.0) with the whole half behind a body cut 25 mm of arch
    from the symphysis removed, as in benchmarks/eval_repair.py."""
    from conftest import shared_path

    ev = _eval_module()
    intact = ev.mask_mesh(shared_path("mandible_masks", f"validation_{name}.nrrd"))
    plane0 = ev.find_symmetry_plane(intact)
    ds = DefectSettings(**ev.defects_for(intact, plane0, sign)["half"])
    region = defect_region(intact, ds, plane0)
    cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)
    return ev, intact, plane0, ds, region, cut


def test_real_half_defect_with_the_plane_given_has_no_seam_step_and_keeps_the_condyle():
    # oncologist_0522c0519, right half: before the section morph the lower border stepped 2.4 mm at
    # the seam with this plane (the two sides differ there); measured after: 0.3-0.5 mm
    ev, intact, plane0, ds, region, cut = _real_half("oncologist_0522c0519", -1)
    rs = RepairSettings(plane={"point": plane0["point"], "normal": plane0["normal"]})
    rep, _, report = repair_model(cut, ds, rs)
    assert report["warp"]["section_morph"]["applied"]
    assert ev.border_step(rep, intact, ds, plane0, "half") <= 1.0
    M = np.asarray(report["plane"]["transform"])
    head = ev.condyle_head(cut, plane0, 1)       # the healthy (left) condyle, reflected
    assert ev.head_distance(head @ M[:3, :3].T + M[:3, 3], rep) < 2.0
    met = ev.surface_metrics(rep, intact, region, n=2000)
    assert met["mean_mm"] < 1.0                   # measured 0.82 mm with the intact mandible's plane


def test_real_half_whose_sides_differ_at_the_cut_meets_the_stump_and_does_not_cross_itself():
    # radiographer_0522c0576, right half, the intact mandible's plane given: the stump keeps a tall
    # alveolus with teeth, the healthy side's is low and toothless. Matched by arc length the morph
    # was refused and the lower border jumped 2.5 mm at the seam; along the normals 0.45 mm. The
    # morph and the seam smoothing turned faces over: the repair crossed itself at 88 faces, now none.
    ev, intact, plane0, ds, region, cut = _real_half("radiographer_0522c0576", -1)
    rs = RepairSettings(plane={"point": plane0["point"], "normal": plane0["normal"]})
    rep, _, report = repair_model(cut, ds, rs)
    morph = report["warp"]["section_morph"]
    assert morph["applied"] and morph["match"] == "along the normals"
    assert ev.border_step(rep, intact, ds, plane0, "half", half_width=1.0) <= 1.0
    assert report["self_intersecting_faces"] == 0
    assert not any(w["code"] == "repair_self_intersecting" for w in report["plane"].get("warnings") or [])
    met = ev.surface_metrics(rep, intact, region, n=2000)
    assert met["mean_mm"] < 1.0 and met["hd95_mm"] < 2.5      # measured 0.73 / 2.08 mm


def test_unfold_smooths_out_only_the_faces_a_displacement_turns_over():
    from mandible_scaffold.repair.model import _face_normals, unfold

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    disp = np.zeros_like(v)
    k = int(np.argmax(v[:, 2]))                  # one vertex slid 3 mm along the surface past its neighbours
    disp[k] = [3.0, 0.0, 0.0]
    far = v[:, 2] < 0
    disp[far] = 0.2 * v[far] / 10.0              # a smooth field elsewhere, which must stay as it is
    turned = np.einsum("ij,ij->i", _face_normals(v, f), _face_normals(v + disp, f)) <= 0
    assert turned.sum() >= 3
    out, info = unfold(v, f, disp)
    assert info["turned_over_before"] == int(turned.sum()) and info["turned_over_after"] == 0
    assert np.all(np.einsum("ij,ij->i", _face_normals(v, f), _face_normals(v + out, f)) > 0)
    assert np.array_equal(out[far], disp[far])
    # a field that turns nothing over is returned unchanged
    same, info0 = unfold(v, f, disp * np.c_[far])
    assert info0["passes"] == 0 and np.array_equal(same, disp * np.c_[far])


def test_real_angle_segment_cuts_meet_outside_the_bone():
    """eval_repair's angle cut on a real mask (Nikolov et al., CC BY 4.0): the old pair (body cut 20 mm
    in front of the gonion, ramus cut 22 mm above it) meets inside the bone and is refused by name;
    angle_cuts moves the body cut forwards until the region leaves the body and the upper ramus apart."""
    from conftest import shared_path

    ev = _eval_module()
    intact = ev.mask_mesh(shared_path("mandible_masks", "validation_radiographer_0522c0727a.nrrd"))
    plane0 = ev.find_symmetry_plane(intact)
    e_lr, e_ap, e_si = ev.frame(plane0)
    g = ev.gonion(intact, plane0, 1)
    body = ev.section_centroid(intact, g - 20 * e_ap + 8 * e_si, e_ap, g - 20 * e_ap + 8 * e_si)
    ramus = ev.section_centroid(intact, g + 22 * e_si - 6 * e_ap, e_si, g + 22 * e_si - 6 * e_ap)
    old = DefectSettings(planes=[dict(point=body.tolist(), normal=e_ap.tolist()),
                                 dict(point=ramus.tolist(), normal=e_si.tolist())], side="left")
    with pytest.raises(ConfigError, match="passes through the bone's cut face"):
        defect_region(intact, old, plane0)
    d, where = ev.angle_cuts(intact, plane0, 1, g)
    assert d is not None and where["body_cut_mm"] > 20        # measured: 40 mm, no tilt
    region = defect_region(intact, DefectSettings(**d), plane0)
    stumps = sorted((c.volume() for c in (to_manifold(intact, "intact") - region.manifold).decompose()), reverse=True)
    assert len(stumps) >= 2 and stumps[1] > 2000               # the upper ramus with condyle and coronoid
    assert region.position == 1


def test_real_midline_gap_filled_by_poisson():
    """repair.hole_fill.method = poisson on a real symphysis gap (Nikolov et al., CC BY 4.0): the
    screened Poisson surface had 28 pinholes there, no closed piece but flecks, and the gap was refused
    as "filled by 0 mm^3"; closed, it fills the gap (12.4 of the loft's 14.4 cm^3)."""
    from conftest import shared_path

    ev = _eval_module()
    intact = ev.mask_mesh(shared_path("mandible_masks", "validation_oncologist_0522c0519.nrrd"))
    plane0 = ev.find_symmetry_plane(intact)
    ds = DefectSettings(**ev.defects_for(intact, plane0, -1)["midline"])
    region = defect_region(intact, ds, plane0)
    cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)
    rep, _, info = repair_model(cut, ds, RepairSettings(hole_fill=HoleFillSettings(method="poisson")))
    assert rep.is_volume and info["hole_fill_method"] == "poisson"
    assert info["poisson_volume_mm3"] > 0.6 * info["loft"]["volume_mm3"]
    assert ev.surface_metrics(rep, intact, region)["mean_mm"] < 2.0     # measured 1.57 mm (the loft: 1.25)


def test_real_half_defect_plane_is_found_and_flagged_as_weakly_fixed():
    # oncologist_0522c0576, left half: the ICP alone ended on a reflection turned 66 deg (the front of
    # the arch slid along the body) and the inlier check refused it (40 %)
    from mandible_scaffold.repair.defect import build_region
    from mandible_scaffold.repair.symmetry import find_symmetry_plane

    ev, intact, plane0, ds, region, cut = _real_half("oncologist_0522c0576", 1)
    plane = find_symmetry_plane(cut, exclude=build_region(cut, ds, None), settings=SymmetrySettings())
    assert ev.plane_angle_deg(plane["normal"], plane0["normal"]) < 5.0      # measured 3.4 deg
    assert plane["jackknife_deg"] > 2.0          # and its uncertainty says so (measured 12.8 deg)


def test_refused_section_morph_becomes_a_warning():
    """A seam closed without its section morph can step: the refusal reaches the user as a
    plane.json warning (console, report box, study summary), not only as a figure in the JSON."""
    from mandible_scaffold.repair.model import _morph_warnings

    one = _morph_warnings({"section_morph": {"applied": False, "why": "the sections differ by up to 15.0 mm"}})
    assert [w["code"] for w in one] == ["repair_seam_not_morphed"] and "15.0 mm" in one[0]["message"]
    assert one[0]["serious"] is False and "repair.plane" in one[0]["message"]
    two = _morph_warnings({"section_morph": {"applied": True, "sections": [
        {"applied": True}, {"applied": False, "why": "the mirror has no cross-section at the cut"}]}})
    assert len(two) == 1 and "cut 2" in two[0]["message"]
    folded = _morph_warnings({"section_morph": {"applied": False, "why": "the morph would fold the surface",
                                                "sections": [{"applied": True}, {"applied": True}]}})
    assert len(folded) == 1 and "fold" in folded[0]["message"]
    assert _morph_warnings({"section_morph": {"applied": True}}) == [] and _morph_warnings({}) == []
    # the mirror sits on the stump's bone (the sample phantom: a tooth at the cut on the healthy side
    # only, 0.02 mm misfit): the message does not blame the plane
    tooth = _morph_warnings({"stumps": [{"rms_before_mm": 0.02}, {"rms_before_mm": 0.03}],
                             "section_morph": {"applied": True, "sections": [
                                 {"applied": False, "why": "the sections differ by up to 11.0 mm"}, {"applied": True}]}})
    assert len(tooth) == 1 and "plane is not the cause" in tooth[0]["message"] and "tooth" in tooth[0]["message"]
    off = _morph_warnings({"stumps": [{"rms_before_mm": 2.5}],
                           "section_morph": {"applied": False, "why": "the sections differ by up to 11.0 mm"}})
    assert "the automatic plane is the usual cause" in off[0]["message"]


# --------------------------------------------------------------------------- the mirror floor of eval_repair


def test_mirror_floor_of_a_symmetric_mandible_is_zero_and_the_best_fit_never_worse(mandible):
    # benchmarks/eval_repair.mirror_floor: what any mirror could do. On an exactly symmetric model
    # the plain reflection is the truth; the rigid fit to the truth must not make it worse.
    from mandible_scaffold.repair.symmetry import reflection_matrix

    ev = _eval_module()
    d = DefectSettings(planes=[HALF], side="left")
    region = defect_region(mandible, d, MID)
    plane = dict(MID, transform=reflection_matrix(MID["point"], MID["normal"]).tolist())
    floor = ev.mirror_floor(mandible, region, plane)
    assert floor["plain-reflection"]["mean_mm"] < 0.1
    assert floor["best-rigid"]["mean_mm"] <= floor["plain-reflection"]["mean_mm"] + 0.05
    assert abs(floor["plain-reflection"]["vol_err_pct"]) < 1.0


def test_mirror_floor_on_a_real_ramus_separates_placement_from_asymmetry():
    # radiographer_0522c0727a, ramus + condyle (measured: plain reflection across the intact
    # mandible's plane 0.82 mm mean / 2.44 mm HD95, best rigid placement 0.32 / 0.91): the two
    # sides' rami have the same shape, the reflection places it 0.5 mm off on average
    from conftest import shared_path

    ev = _eval_module()
    intact = ev.mask_mesh(shared_path("mandible_masks", "validation_radiographer_0522c0727a.nrrd"))
    plane0 = ev.find_symmetry_plane(intact)
    ds = DefectSettings(**ev.defects_for(intact, plane0, 1)["ramus"])
    floor = ev.mirror_floor(intact, defect_region(intact, ds, plane0), plane0)
    plain, best = floor["plain-reflection"], floor["best-rigid"]
    assert best["mean_mm"] < 0.6 and best["hd95_mm"] < 1.5
    assert best["mean_mm"] < plain["mean_mm"] - 0.2


def test_one_stump_repair_with_an_automatic_plane_is_always_flagged(mandible):
    # on the shared masks an automatic plane left 13 of 14 whole-half repairs off target, 3 of them
    # with a small jackknife spread: a one-stump repair on an automatic plane always says so
    d = DefectSettings(planes=[HALF], side="left")
    cut, _ = _cut(mandible, d)
    _, _, auto = repair_model(cut, d, FAST)
    codes = [w["code"] for w in auto["plane"].get("warnings", [])]
    assert "repair_plane_one_stump" in codes or "repair_plane_uncertain" in codes
    assert not ("repair_plane_one_stump" in codes and "repair_plane_uncertain" in codes)
    # the turn's effect is this repair's own figure: twice sin(1 deg) times the substitute's reach
    reach = auto["plane"]["uncertainty"]["far_end_mm"]
    assert 40 < reach < 150
    if "repair_plane_one_stump" in codes:
        msg = next(w["message"] for w in auto["plane"]["warnings"] if w["code"] == "repair_plane_one_stump")
        assert f"{2 * np.sin(np.radians(1.0)) * reach:.1f} mm" in msg and "repair.plane" in msg
    _, _, given = repair_model(cut, d, RepairSettings(plane=MID, symmetry=SymmetrySettings(n_samples=3000)))
    codes = [w["code"] for w in given["plane"].get("warnings", [])]
    assert "repair_plane_one_stump" not in codes and "repair_plane_uncertain" not in codes


def test_given_plane_from_landmarks_is_checked_against_the_bone(mandible):
    d = DefectSettings(planes=[dict(point=[20, -38, 0], normal=[1, 0.5, 0]),
                               dict(point=[38, -14, 0], normal=[1, 0.3, 0])], side="left")
    cut, region = _cut(mandible, d)
    # midline points as 3D Slicer shows them (RAS): the same plane x = 0
    marks = {"chin": [0.0, 45.0, -5.0], "back": [0.0, -10.0, 10.0], "top": [0.0, 30.0, 25.0]}
    rs = RepairSettings(plane={"landmarks": marks, "frame": "RAS"}, local_registration_mm=0,
                        symmetry=SymmetrySettings(n_samples=3000))
    rep, _, report = repair_model(cut, d, rs)
    plane = report["plane"]
    assert plane["method"] == "given: 3 landmarks (RAS)" and plane["landmarks"]["chin"] == [-0.0, -45.0, -5.0]
    assert np.allclose(plane["normal"], [1, 0, 0]) and plane["agreement"]["inlier_fraction"] > 0.9
    assert plane["confidence"] == plane["agreement"]["inlier_fraction"]
    assert _distances_in_region(rep, mandible, region).mean() < 0.1
    # the same points read as LPS, shifted 8 mm off the midline: refused, naming the setting and the frame
    off = {k: [v[0] + 8.0, v[1], v[2]] for k, v in marks.items()}
    rs_bad = RepairSettings(plane={"landmarks": off}, local_registration_mm=0, symmetry=SymmetrySettings(n_samples=3000))
    with pytest.raises(QAError) as err:
        repair_model(cut, d, rs_bad)
    msg = str(err.value)
    assert "repair.plane (3 landmarks (LPS))" in msg and "min_inlier_fraction" in msg and "set frame: RAS" in msg


def test_given_plane_check_on_a_real_half_separates_the_midline_from_a_wrong_plane():
    # oncologist_0522c0519, right half cut away: across the intact mandible's own plane 98 % of the bone
    # left mirrors onto bone (measured); the same plane 5 mm to the side 37 %, read in the wrong frame
    # (RAS for LPS) 21 %. The repair's bar is repair.symmetry.min_inlier_fraction (0.6).
    from mandible_scaffold.repair.symmetry import plane_agreement

    ev, intact, plane0, ds, region, cut = _real_half("oncologist_0522c0519", -1)
    p, n = np.asarray(plane0["point"]), np.asarray(plane0["normal"])
    flip = np.array([-1.0, -1.0, 1.0])
    ok = plane_agreement(cut, p, n, exclude=region)["inlier_fraction"]
    moved = plane_agreement(cut, p + 5.0 * n, n, exclude=region)["inlier_fraction"]
    ras = plane_agreement(cut, p * flip, n * flip, exclude=region)["inlier_fraction"]
    assert ok > 0.9 and moved < 0.5 and ras < 0.5


def test_withheld_plane_of_a_symmetric_mandible_places_the_substitute_exactly(mandible):
    # benchmarks/eval_repair.withheld_plane: the intact model's plane refitted with the half's bone
    # withheld. On an exactly symmetric model it is the true plane, and a plane turned by 2 deg
    # displaces the substitute by millimetres (2 x 2 deg over ~50 mm of reach)
    from scipy.spatial.transform import Rotation

    from mandible_scaffold.repair.symmetry import reflection_matrix

    ev = _eval_module()
    d = DefectSettings(planes=[HALF], side="left")
    region = defect_region(mandible, d, MID)
    plane = dict(MID, transform=reflection_matrix(MID["point"], MID["normal"]).tolist())
    turned = reflection_matrix(MID["point"], Rotation.from_euler("z", 2, degrees=True).apply(MID["normal"]))
    out = ev.withheld_plane(mandible, region, plane, turned)
    assert out["plane_withheld_deg"] < 0.5 and out["placement_withheld_mm"] < 0.3
    assert 1.0 < out["placement_mm"] < 5.0


def test_section_morph_matches_along_normals_where_one_section_has_a_part_the_other_lacks():
    """A stump whose section is 30 mm tall (an alveolus with teeth) against a mirror whose section
    is 17 mm tall and reaches 2 mm lower (the other side toothless, its lower border lower): matched
    by arc length every point is shifted by the missing part and the morph was refused, so the seam
    kept the 2 mm step of the lower border. Matched along the mirror's normals, the lower border
    and both sides meet the stump's; the missing top follows its neighbours."""
    from types import SimpleNamespace

    from mandible_scaffold.repair.model import _section_morph

    def rect(z0, z1, n=200):
        y, z = 5.0, np.linspace(z0, z1, n // 4, endpoint=False)
        ys = np.linspace(-y, y, n // 4, endpoint=False)
        return np.vstack([np.c_[np.zeros_like(ys), ys, np.full_like(ys, z0)],
                          np.c_[np.zeros_like(z), np.full_like(z, y), z],
                          np.c_[np.zeros_like(ys), ys[::-1], np.full_like(ys, z1)],
                          np.c_[np.zeros_like(z), np.full_like(z, -y), z[::-1]]])

    stump = rect(-15.0, 15.0)
    c = stump.mean(axis=0)
    section = SimpleNamespace(point=np.zeros(3), normal=np.array([1.0, 0.0, 0.0]), loop=stump, centroid=c,
                              radius=float(np.sqrt(np.mean(np.sum((stump - c) ** 2, axis=1)))))
    mirror = trimesh.creation.box(bounds=[[-20.0, -5.0, -17.0], [20.0, 5.0, 0.0]])
    mirror = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(mirror.vertices, mirror.faces, 1.0))
    v = np.asarray(mirror.vertices, float)
    disp, info = _section_morph(v, mirror.faces, section)
    assert info["applied"] and info["match"] == "along the normals"
    assert info["arc_length_max_mm"] > 0.8 * section.radius        # the arc-length match is refused
    near_cut = np.abs(v[:, 0]) < 2.0
    bottom = near_cut & (v[:, 2] < -16.9) & (np.abs(v[:, 1]) < 3.0)
    sides = near_cut & (np.abs(np.abs(v[:, 1]) - 5.0) < 1e-6) & (v[:, 2] > -12) & (v[:, 2] < 2)
    # the lower border is lifted onto the stump's (2 mm), the sides stay where both sections agree
    assert np.allclose(disp[bottom, 2], 2.0, atol=0.3)
    assert np.abs(disp[sides, 1]).max() < 0.3
    # a mirror section that misses the stump's over most of it is still refused
    far = trimesh.creation.box(bounds=[[-20.0, 15.0, -17.0], [20.0, 40.0, 5.0]])
    far = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(far.vertices, far.faces, 1.0))
    _, info_far = _section_morph(np.asarray(far.vertices, float), far.faces, section)
    assert not info_far["applied"] and "along its normals" in info_far["why"]
    # so is one with a part the stump lacks (a tooth the healthy side keeps at the cut): the
    # morph would squash it onto the stump's crest
    tooth = to_trimesh(to_manifold(trimesh.creation.box(bounds=[[-20.0, -5.0, -15.0], [20.0, 5.0, 15.0]]), "jaw")
                       + to_manifold(trimesh.creation.box(bounds=[[-20.0, -2.0, 14.0], [20.0, 2.0, 28.0]]), "tooth"))
    tooth = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(tooth.vertices, tooth.faces, 1.0))
    _, info_tooth = _section_morph(np.asarray(tooth.vertices, float), tooth.faces, section)
    assert not info_tooth["applied"] and "a part the stump's lacks" in info_tooth["why"]


# --------------------------------------------------------------------------- no repair crashes (issue 27)


def _square_section(half: float, n: int = 200):
    """A stump section: a square of side 2 * ``half`` mm in the plane x = 0, normal +x into the region."""
    from types import SimpleNamespace

    s = np.linspace(-half, half, n // 4, endpoint=False)
    c = np.full_like(s, half)
    loop = np.vstack([np.c_[0 * s, s, -c], np.c_[0 * s, c, s], np.c_[0 * s, -s, c], np.c_[0 * s, -c, -s]])
    return SimpleNamespace(point=np.zeros(3), normal=np.array([1.0, 0.0, 0.0]), loop=loop, centroid=loop.mean(axis=0),
                           radius=float(np.sqrt(np.mean(np.sum(loop ** 2, axis=1)))))


def test_section_morph_refuses_a_sliver_of_mirror_bone_at_the_cut():
    """Issue 27: a real symphysis cut stopped with ``IndexError: index 53 is out of bounds for axis 0
    with size 20`` in the section morph. The mirror's only section near the cut was a sliver (a few
    mm around) inside the stump's; matched along its normals, the smoothing kernel (2 mm over points
    0.03 mm apart) was longer than the loop and the padded loop lost points. A 1 mm sliver in a 14 mm
    section reproduces it (the old code: IndexError at the same line); now the sliver is no section to
    morph onto the stump, and the reason says so."""
    from mandible_scaffold.repair.model import _section_morph

    section = _square_section(7.0)
    sliver = trimesh.creation.box(bounds=[[-3.0, -0.5, -0.5], [3.0, 0.5, 0.5]])
    disp, info = _section_morph(np.asarray(sliver.vertices, float), sliver.faces, section)
    assert disp is None and not info["applied"]
    assert "sliver" in info["why"] and "196 mm²" in info["why"]
    # a section of the same bone (14 x 12 mm against 14 x 14) is still morphed
    bone = trimesh.creation.box(bounds=[[-3.0, -7.0, -6.0], [3.0, 7.0, 6.0]])
    bone = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(bone.vertices, bone.faces, 1.0))
    disp, info = _section_morph(np.asarray(bone.vertices, float), bone.faces, section)
    assert info["applied"] and disp.shape == bone.vertices.shape


def test_normal_match_keeps_every_point_of_a_finely_sampled_loop():
    """The cyclic smoothing of the normal match returns one displacement per point of the mirror's
    loop, also when its kernel (sigma 2 mm) is longer than the whole loop (128 points on 4 mm)."""
    from mandible_scaffold.repair.defect import unit
    from mandible_scaffold.repair.model import _normal_match, _oriented_loop

    nrm = np.array([1.0, 0.0, 0.0])
    a = _oriented_loop(_square_section(7.0).loop, nrm, 128)
    th = np.linspace(0, 2 * np.pi, 128, endpoint=False)
    b = np.c_[0 * th, 0.64 * np.cos(th), 0.64 * np.sin(th)]
    b = _oriented_loop(b, nrm, 128)
    across = unit(np.cross(np.roll(b, -1, axis=0) - np.roll(b, 1, axis=0), nrm))
    d, ok = _normal_match(a, b, across, nrm, 8.0)
    # the old padding (the loop's ends sliced off) gave 2 points here, not 128
    assert d.shape == b.shape and ok.mean() > 0.5 and np.all(np.isfinite(d))


def _sweep_module():
    from conftest import benchmark_module

    return benchmark_module("sweep_repair")


def test_sweep_of_real_cuts_ends_in_a_repair_or_a_reason():
    """A small part of benchmarks/sweep_repair.py (issue 27, item 5) on one shared mask (Nikolov et al.,
    CC BY 4.0): a 45 mm midline cut off centre, a lateral segment far back at the ramus, the whole half
    behind a cut 10 mm from the symphysis, the ramus above a cut 39 mm over the gonion. Each run ends
    in a repair (a closed volume) or a ScaffoldError, none in another exception."""
    from conftest import shared_path

    sw = _sweep_module()
    path = shared_path("mandible_masks", "validation_oncologist_0522c0014.nrrd")
    intact = sw.ev.mask_mesh(path)
    plane = sw.ev.find_symmetry_plane(intact)
    arch = sw.arch(intact, plane)
    rows = [sw.run_one(intact, plane, "oncologist_0522c0014", kind, sign, k, arch_=arch)
            for kind, sign, k in (("midline", -1, 9), ("lateral", 1, 9), ("half", -1, 0), ("ramus", 1, 9))]
    for r in rows:
        assert r["outcome"] in ("repair", "refused", "not placed"), (r["kind"], r.get("error"), r.get("traceback"))
        if r["outcome"] == "refused":
            assert len(r["error"]) > 40     # a reason, not a bare class name
    assert sum(r["outcome"] == "repair" for r in rows) >= 3     # measured: all four repaired
    assert f"| all | 4 | {sum(r['outcome'] == 'repair' for r in rows)} |" in sw.summary(rows)


def test_shape_measures_see_a_taller_chin_that_mean_distances_forgive(mandible):
    """benchmarks/eval_repair.shape_measures (issue 27, item 4) on the synthetic mandible: against
    itself every measure is 0; stretched 10 % in height about z = 0, the symphysis (22 mm tall in the
    mid-sagittal section) is 2.2 mm taller, the chin no further forward, the lower border (at z = -11)
    1.1 mm lower all along with no step."""
    ev = _eval_module()
    arch = ev.arch_centreline(mandible, MID)
    same = ev.shape_measures(mandible, mandible, MID, arch, -22.0, 22.0)
    assert abs(same["symphysis_height_err_mm"]) < 1e-9 and abs(same["chin_projection_err_mm"]) < 1e-9
    assert same["lower_border_dev_max_mm"] < 1e-9 and same["lower_border_sections_missed"] == 0
    tall = mandible.copy()
    tall.vertices = tall.vertices * [1.0, 1.0, 1.1]
    m = ev.shape_measures(tall, mandible, MID, arch, -22.0, 22.0)
    assert m["symphysis_height_mm"] == pytest.approx(22.0, abs=0.3)
    assert m["symphysis_height_err_mm"] == pytest.approx(2.2, abs=0.1)
    assert abs(m["chin_projection_err_mm"]) < 0.05
    assert m["lower_border_dev_max_mm"] == pytest.approx(1.1, abs=0.15) and m["lower_border_step_mm"] < 0.1
