"""Segmentation on real radiotherapy CTs (coarse grids, dental metal), the shape prior and the
quality account.

Data: OpenKBP, A. Babier et al., "OpenKBP: The open-access knowledge-based planning grand
challenge and dataset", Medical Physics 48:5549-5561 (2021); CTs from The Cancer Imaging Archive.
The mean mandible is built from the clinical masks of Nikolov et al. (arXiv:1809.04430; TCIA,
CC BY 4.0). The whole set is evaluated by ``benchmarks/eval_segmentation.py``; these tests run a
few cases chosen to span it.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_path
from mandible_scaffold.config import SegmentationSettings
from mandible_scaffold.errors import InputError
from mandible_scaffold.segmentation.bone_window import adapted_hu_min
from mandible_scaffold.segmentation.isolation import isolate_mandible
from mandible_scaffold.segmentation.quality import quality_account
from mandible_scaffold.ct.volume import Volume

# A spread of the set: 3.9 mm pixels with trace metal (pt_1); 5.1 mm pixels, heavy metal in an
# extended-range scan up to 21,551 HU (pt_100); 4.7 mm pixels, field of view cut at the condyles
# (pt_37); the scan with the lowest Dice of a pilot run of 28 (pt_119); 4.75 mm pixels (pt_7).
SUBSET = ["pt_1", "pt_100", "pt_37", "pt_119", "pt_7"]


def _case(pid):
    import warnings

    from mandible_scaffold.ct.readers import read_volume_file

    folder = shared_path("openkbp_train")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ct = read_volume_file(folder / f"train-pats_{pid}_ct.nii.gz")
        truth = read_volume_file(folder / f"train-pats_{pid}_mandible.nii.gz")
    return ct, np.asarray(truth.data) > 0


def _dice(a, b):
    return 2.0 * np.count_nonzero(a & b) / (np.count_nonzero(a) + np.count_nonzero(b))


@pytest.mark.shared
@pytest.mark.parametrize("pid", SUBSET)
def test_openkbp_default_settings_find_the_mandible(pid):
    ct, truth = _case(pid)
    mask, rep = isolate_mandible(ct, SegmentationSettings())
    d = _dice(mask.data, truth)
    # whole set (eval_segmentation.py): 112 of 112 found, Dice median 0.87, p10 0.80, min 0.74;
    # this subset seen 0.77 (pt_119) .. 0.88
    assert d >= 0.68, f"{pid}: Dice {d:.3f}"
    assert 0.6 <= mask.data.sum() / truth.sum() <= 1.5
    assert rep["method_used"] == "shape_prior" and rep["grid"]["coarse"]
    # the window is adapted to the coarse voxels and says so
    info = rep["hu_window_adapted"]
    assert info["hu_min"] < 516 and "lowered from 516" in info["why"]
    assert any(w["code"] == "segmentation_coarse_grid" for w in rep["warnings"] if isinstance(w, dict))
    q = rep["quality"]
    assert q["passed"] and {r["check"] for r in q["reasons"]} >= {
        "volume", "shape", "completeness", "symmetry", "condyles", "inferior_border", "position"}


def test_adapted_window_is_the_papers_at_fine_voxels():
    data = np.full((20, 20, 20), 40, np.int16)
    assert adapted_hu_min(data, (0.5, 0.5, 1.0), 516)[0] == 516
    lo, info = adapted_hu_min(data, (4.0, 4.0, 4.0), 516)
    # a 1 mm cortex fills a quarter of a 4 mm voxel: a quarter of the way from soft tissue (40)
    assert lo == pytest.approx(40 + 0.25 * (516 - 40))
    assert info["cortex_fraction"] == pytest.approx(0.25)


@pytest.mark.shared
def test_seed_in_the_bone_window_is_accepted_and_steers():
    ct, truth = _case("pt_1")
    hu = ct.data
    # the voxel of the clinical contour nearest 1097 HU (a seed once refused as "not in bone")
    cand = np.argwhere(truth & (hu >= 516) & (hu <= 3071))
    ijk = cand[np.argmin(np.abs(hu[tuple(cand.T)] - 1097))]
    seed = ct.index_to_world(ijk[None].astype(float))[0]
    mask, rep = isolate_mandible(ct, SegmentationSettings(seed_mm=tuple(float(v) for v in seed)))
    assert mask.data[tuple(ijk)]
    assert _dice(mask.data, truth) >= 0.75
    # a seed in soft tissue is refused with the HU found and what to do
    soft = np.argwhere((hu > 0) & (hu < 100) & ~truth)[0]
    p = ct.index_to_world(soft[None].astype(float))[0]
    with pytest.raises(InputError, match=r"not in bone \(HU .* bone window 516\.\.3071\); move it"):
        isolate_mandible(ct, SegmentationSettings(seed_mm=tuple(float(v) for v in p)))


@pytest.mark.shared
def test_quality_account_flags_what_is_not_a_mandible():
    ct, truth = _case("pt_1")
    good = quality_account(ct.with_data(truth), hu=ct)
    assert good["passed"] and good["score"] >= 0.8          # seen 1.0
    # the same mask moved 30 mm up: into the maxilla (bone under its "chin")
    k = int(round(30 / ct.spacing[2]))
    up = np.zeros_like(truth)
    up[:, :, :-k] = truth[:, :, k:]                          # k runs superior -> inferior
    moved = quality_account(ct.with_data(up), hu=ct)
    pos = {r["check"]: r for r in moved["reasons"]}["position"]
    assert not pos["ok"] and not moved["passed"]           # seen bone-ness 0.58 under the chin
    # the left half of the body and ramus cut away: border, symmetry or completeness flagged
    xyz = ct.index_to_world(np.argwhere(truth).astype(float))
    half = truth.copy()
    cut = np.argwhere(truth)[xyz[:, 0] > np.median(xyz[:, 0]) + 5]
    half[tuple(cut.T)] = False
    q = quality_account(ct.with_data(half), hu=ct)
    failed = {r["check"] for r in q["reasons"] if not r["ok"]}
    assert failed & {"inferior_border", "symmetry", "completeness", "condyles"}
    assert q["score"] < good["score"]
    # a box of bone is refused outright
    box = np.zeros_like(truth)
    box[40:70, 40:70, 40:60] = True
    qb = quality_account(ct.with_data(box), hu=ct)
    assert not qb["passed"]


@pytest.mark.shared
def test_defect_region_is_not_held_against_the_mask():
    from mandible_scaffold.segmentation.quality import defect_exclusion

    ct, truth = _case("pt_1")
    xyz = ct.index_to_world(np.argwhere(truth).astype(float))
    # a 25 mm segmental gap in the left body (x to the left, LPS), between two planes normal to x
    x0 = np.median(xyz[:, 0]) + 10.0
    gap = (xyz[:, 0] > x0) & (xyz[:, 0] < x0 + 25) & (xyz[:, 2] < np.percentile(xyz[:, 2], 60))
    cut = truth.copy()
    cut[tuple(np.argwhere(truth)[gap].T)] = False
    defect = {"planes": [{"point": [float(x0), 0.0, 0.0], "normal": [1.0, 0.0, 0.0]},
                         {"point": [float(x0 + 25), 0.0, 0.0], "normal": [1.0, 0.0, 0.0]}]}
    ex = defect_exclusion(ct.with_data(cut), defect)
    assert ex[tuple(np.argwhere(truth)[gap][0])]
    with_ex = quality_account(ct.with_data(cut), exclude=ex, hu=ct)
    without = quality_account(ct.with_data(cut), hu=ct)
    border = {r["check"]: r for r in with_ex["reasons"]}["inferior_border"]
    assert border["ok"]
    assert with_ex["score"] >= without["score"] - 0.05


@pytest.mark.shared
def test_mean_mandible_fit_locates_the_mandible():
    from mandible_scaffold.segmentation import isolation as seg
    from mandible_scaffold.segmentation.shape_prior import fit_template, load_template, prior_on_grid

    t = load_template()
    assert t.n_samples == 28 and 55e3 <= t.volume_mm3 <= 90e3      # 14 masks, each mirrored
    # the prior has no side: it equals its mirror image about its own mid-sagittal plane
    ct, truth = _case("pt_7")
    fi = seg._midsagittal_frame(ct.data >= 516, ct.affine)
    fit = fit_template(ct, t, None if fi is None else fi[:2])
    P = prior_on_grid(fit, ct, t)
    assert _dice(P >= 0.5, truth) >= 0.6                             # seen 0.72
    assert all(0.7 <= s <= 1.3 for s in fit.params["scale"])


@pytest.mark.shared
def test_scale_prior_keeps_the_rami_on_a_coarse_scan():
    """pt_87 (4.7 mm pixels, faint rami under the skull base): unpriced, the fit shrank to scales
    0.84/0.67/0.81 and the mask, bounded by it, lost the upper rami (volume 0.58 x the clinical
    contour, Dice 0.72)."""
    ct, truth = _case("pt_87")
    mask, rep = isolate_mandible(ct, SegmentationSettings())
    assert min(rep["shape_prior"]["scale"]) >= 0.8                     # seen 0.88
    assert mask.data.sum() / truth.sum() >= 0.75                       # seen 0.83
    assert _dice(mask.data, truth) >= 0.8                              # seen 0.83
    assert rep["quality"]["passed"]


def test_template_builder_on_two_masks(tmp_path):
    """The builder's mean of two (mirrored) shapes: a symmetric mandible-like probability map."""
    from mandible_scaffold.segmentation.shape_prior import build_template, load_template, save_template

    folder = shared_path("mandible_masks")
    from mandible_scaffold.ct.readers import _read_array_file

    masks = []
    for f in sorted(folder.glob("validation_oncologist_*.nrrd"))[:2]:
        v = _read_array_file(f)
        masks.append(Volume((np.asarray(v.data) > 0).astype(np.uint8), v.affine))
    t = build_template(masks, spacing_mm=3.0, iterations=1)
    save_template(tmp_path / "t.npz", t)
    t2 = load_template(tmp_path / "t.npz")
    assert t2.n_samples == 4
    vols = [np.count_nonzero(np.asarray(m.data)) * m.voxel_volume for m in masks]
    v_mean = np.count_nonzero(t2.prob >= 0.5) * t2.spacing ** 3
    assert 0.7 * np.mean(vols) <= v_mean <= 1.3 * np.mean(vols)
    # left-right symmetric: the map and its mirror about the centroid's sagittal plane agree
    core = t2.prob >= 0.5
    idx = np.argwhere(core)
    x = idx[:, 0] * t2.spacing + t2.origin[0]
    assert abs(np.median(x)) < 3 * t2.spacing


def test_defect_exclusion_is_the_plane_geometry():
    """The exclusion mask, computed from the affine without an (N, 3) array of voxel centres, is
    exactly the per-voxel half-space test (two planes, one plane, box) on an oblique grid."""
    from mandible_scaffold.segmentation.quality import defect_exclusion
    from mandible_scaffold.ct.volume import affine_from

    rot = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    v = Volume(np.zeros((40, 35, 30), bool), affine_from([0.7, 0.9, 1.3], [-20, -15, -10], rot))
    v.data[10:30, 10:25, 5:20] = True
    xyz = v.index_to_world(np.argwhere(np.ones(v.shape, bool)).astype(float))
    c = xyz.mean(axis=0)
    p0, p1 = c - [4, 0, 0], c + [5, 1, 0]
    n0, n1 = np.array([1, .2, 0]) / np.hypot(1, .2), np.array([.8, 0, .3]) / np.hypot(.8, .3)
    two = defect_exclusion(v, {"planes": [{"point": list(p0), "normal": [1.0, 0.2, 0.0]},
                                          {"point": list(p1), "normal": [0.8, 0.0, 0.3]}]}, 2.0).ravel()
    ref = (((xyz - p0) @ n0) * np.sign((p1 - p0) @ n0) >= -2) & (((xyz - p1) @ n1) * np.sign((p0 - p1) @ n1) >= -2)
    assert np.array_equal(two, ref) and 0 < two.sum() < two.size
    box = defect_exclusion(v, {"box": {"min_mm": list(c - 5), "max_mm": list(c + [5, 6, 7])}}, 1.0).ravel()
    assert np.array_equal(box, np.all((xyz >= c - 6) & (xyz <= c + [6, 7, 8]), axis=1)) and box.any()
    one = defect_exclusion(v, {"planes": [{"point": list(p1), "normal": [1.0, 0.0, 0.0]}]}, 2.0).ravel()
    cen = v.index_to_world(np.argwhere(v.data).mean(axis=0)[None])[0]
    assert np.array_equal(one, ((xyz - p1) @ [1, 0, 0]) * -np.sign((cen - p1) @ [1, 0, 0]) >= -2) and one.any()


def test_one_stump_exclusion_takes_the_far_end_of_the_side_not_the_centroid():
    """A half cut in a CT: every voxel is non-zero and the head's centre lies behind a body cut, so the
    centroid rule excluded the front (98 % of the bone left on OpenKBP pt_1). With the side, the
    excluded half-space is the one towards that half's condyle, whichever way the normal is given."""
    from mandible_scaffold.segmentation.quality import defect_exclusion
    from mandible_scaffold.ct.volume import affine_from

    v = Volume(np.full((60, 60, 40), 40.0, np.float32), affine_from([1.0, 1.0, 1.0], [-30, -30, -20], np.eye(3)))
    xyz = v.index_to_world(np.argwhere(np.ones(v.shape, bool)).astype(float))
    p = np.array([12.0, -8.0, -5.0])                        # a left body cut, 25 mm along the arch
    n = np.array([0.5, 0.85, 0.0]) / np.hypot(0.5, 0.85)     # the arch's tangent: back and out
    for normal in (n, -n):
        ex = defect_exclusion(v, {"planes": [{"point": p.tolist(), "normal": normal.tolist()}], "side": "left"},
                              2.0).ravel()
        assert np.array_equal(ex, (xyz - p) @ n >= -2.0)
    behind = xyz[ex]
    assert behind[:, 1].mean() > p[1]                          # posterior (LPS +y) of the cut
    # a right half cut (the mirror image) excludes the mirror image
    pr, nr = p * [-1, 1, 1], n * [-1, 1, 1]
    exr = defect_exclusion(v, {"planes": [{"point": pr.tolist(), "normal": (-nr).tolist()}], "side": "right"},
                           2.0).ravel()
    assert np.array_equal(exr, (xyz - pr) @ nr >= -2.0)
    # a ramus cut (horizontal) excludes what lies above it
    up = defect_exclusion(v, {"planes": [{"point": [20.0, 10.0, 0.0], "normal": [0.0, 0.0, -1.0]}],
                              "side": "left"}, 0.0).ravel()
    assert np.array_equal(up, xyz[:, 2] >= 0.0)
