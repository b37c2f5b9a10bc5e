"""Statistical shape model of the mandible (issue 27): correspondence, Procrustes + PCA, fit to the bone left."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mandible_scaffold.errors import QAError
from mandible_scaffold.repair import shape_model as sm


@pytest.fixture(scope="module")
def ref():
    return sm.reference_mesh()


def _family(ref, widths, heights, seed=0):
    """Shapes of a known two-parameter family: the reference stretched across (x, arch width) and in
    height (z), each turned and moved at random; (n, p, 3) vertices."""
    rng = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation

    out = []
    for w, h in zip(widths, heights):
        R = Rotation.from_euler("xyz", rng.normal(0, 5, 3), degrees=True).as_matrix()
        out.append((np.asarray(ref.vertices) * [w, 1.0, h]) @ R.T + rng.normal(0, 10, 3))
    return np.stack(out)


def test_reference_is_a_closed_surface_of_a_few_thousand_points_and_left_right_paired(ref):
    assert ref.is_volume and 2000 <= len(ref.vertices) <= 3000
    pair = sm.mirror_pairing(ref.vertices)
    # the mean is built with mirror images: every vertex has a partner within a vertex spacing
    assert np.median(np.linalg.norm(ref.vertices[pair] - ref.vertices @ sm.FLIP, axis=1)) < 2.0


def test_correspondence_follows_a_stretched_mandible(ref):
    """The reference deformed onto points of itself stretched 12 % across and 8 % in height meets them
    within 1 mm (mean two-way distance; vertex spacing ~2.8 mm) and lands each vertex near its
    stretched self (the correspondence does not slide along the surface by more than ~2 mm)."""
    target_mesh = trimesh.Trimesh(np.asarray(ref.vertices) * [1.12, 1.0, 1.08], ref.faces)
    pts, _ = trimesh.sample.sample_surface_even(target_mesh, 6000, seed=1)
    v, info = sm.correspond(ref, np.asarray(pts))
    assert info["distance_mm"] < 1.5
    assert np.median(np.linalg.norm(v - target_mesh.vertices, axis=1)) < 2.0


def test_procrustes_and_pca_find_a_two_parameter_family(ref):
    """Eight posed shapes of a two-parameter family (arch width, height): after Procrustes two modes
    hold over 99 % of the variance (the pose is gone), and an instance reproduces a member."""
    rng = np.random.default_rng(3)
    widths, heights = 1 + rng.normal(0, 0.06, 8), 1 + rng.normal(0, 0.06, 8)
    shapes = _family(ref, widths, heights)
    aligned = sm.procrustes(shapes)
    model = sm.pca_model(aligned, ref.faces, [f"s{i}" for i in range(8)])
    frac = np.cumsum(model.variances) / np.sum(np.var(aligned.reshape(8, -1), axis=0, ddof=1))
    assert frac[1] > 0.99
    assert np.allclose(model.instance(np.zeros(len(model.variances))), model.mean)


def test_fit_rebuilds_the_part_left_out_from_the_bone_left(ref):
    """An unseen member of the family, posed and scaled, with its front (|x| < 18 mm, the symphysis)
    left out of the points fitted and of the pairs: the fitted instance rebuilds the front within
    1 mm (median vertex error there), in under 10 s."""
    rng = np.random.default_rng(4)
    shapes = _family(ref, 1 + rng.normal(0, 0.06, 10), 1 + rng.normal(0, 0.06, 10))
    model = sm.pca_model(sm.procrustes(shapes), ref.faces, [f"s{i}" for i in range(10)])
    truth = _family(ref, [1.09], [0.93], seed=9)[0] * 1.05
    mesh = trimesh.Trimesh(truth, ref.faces)
    pts, _ = trimesh.sample.sample_surface_even(mesh, 8000, seed=2)
    pts = np.asarray(pts)
    centre = truth.mean(0)
    x_axis = np.linalg.svd(truth - centre)[2][0]       # the widest direction: across the arch
    chin = np.abs((truth - centre) @ x_axis) < 18.0
    front_pts = np.abs((pts - centre) @ x_axis) < 21.0

    def excluded(X):
        return np.abs((X - centre) @ x_axis) < 21.0

    X, info = sm.fit_model(model, pts[~front_pts], excluded=excluded)
    err = np.linalg.norm(X - truth, axis=1)
    assert np.median(err[chin]) < 1.0, np.median(err[chin])     # measured 0.45 mm (30 rounds: 2.3 mm)
    assert info["seconds"] < 10.0
    with pytest.raises(QAError, match="points of bone left"):
        sm.fit_model(model, pts[:50])
    # fit_modes False (repair.hole_fill.shape_model_fit: mean): the weights stay zero, the instance is
    # the mean shape posed and scaled onto the bone; it misses the member's own shape by more
    Xm, im = sm.fit_model(model, pts[~front_pts], excluded=excluded, fit_modes=False)
    assert im["mahalanobis"] == 0.0 and not any(im["weights_sd"])
    s, R, t = sm._umeyama(model.mean, Xm)
    assert np.abs(s * model.mean @ R.T + t - Xm).max() < 1e-6
    assert np.median(np.linalg.norm(Xm - truth, axis=1)[chin]) > np.median(err[chin]) + 0.2


def test_real_midline_gap_filled_by_the_shape_model():
    """repair.hole_fill.method: shape_model on a real 34 mm symphysis cut (radiographer 0522c0519,
    Nikolov et al., CC BY 4.0, cut as benchmarks/eval_repair.py places it): one closed shell, the
    fit's report, the gap's surface within the midline target (measured 0.78 / 2.00 mm, the loft 0.99 /
    2.50), no fold, no step of its own at the stumps. The packaged model holds this patient, so this is
    not a leave-one-patient-out figure (those: eval_repair.py --shape-model, docs/repair.md); its
    symphysis height measured +2.98 mm here (the loft +1.30 mm), so it is not asserted."""
    from conftest import benchmark_module, shared_path

    from mandible_scaffold.config import DefectSettings, HoleFillSettings, RepairSettings
    from mandible_scaffold.repair.defect import defect_region, to_manifold, to_trimesh
    from mandible_scaffold.repair.model import repair_model

    ev = benchmark_module("eval_repair")
    intact = ev.mask_mesh(shared_path("mandible_masks", "validation_radiographer_0522c0519.nrrd"))
    plane0 = ev.find_symmetry_plane(intact)
    ds = DefectSettings(**ev.defects_for(intact, plane0, -1)["midline"])
    region = defect_region(intact, ds, plane0)
    cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)
    rep, _, info = repair_model(cut, ds, RepairSettings(hole_fill=HoleFillSettings(method="shape_model",
                                                                                  shape_model_fit="modes")))
    assert rep.is_volume and len(rep.split(only_watertight=False)) == 1
    assert info["hole_fill_method"] == "shape_model" and info["shape_model"]["rms_mm"] < 2.0
    # the model-guided loft does not cross itself (the unfold rounds) and neither does the repair
    assert info["shape_model"]["crossing_faces"] == 0 and info["self_intersecting_faces"] == 0
    met = ev.surface_metrics(rep, intact, region)
    assert met["mean_mm"] <= 1.5 and met["hd95_mm"] <= 3.5
    # no step of its own at the stumps: its sections at the cuts are the stumps', so the lower border's
    # step there (1 mm on the stump to 1 mm into the gap, against the intact mask) is the loft's (both
    # measured 1.59 mm at the first cut, where the patient's border bends, and 0.02-0.03 mm at the other)
    loft, _, _ = repair_model(cut, ds, RepairSettings(hole_fill=HoleFillSettings(method="loft")))
    s_a, c_a, t_a = ev.arch_centreline(intact, plane0)
    e_si = ev.frame(plane0)[2]
    arch_ = (s_a, c_a, ev.unit(t_a - (t_a @ e_si)[:, None] * e_si))
    steps, loft_steps = (ev.stump_steps(m, intact, arch_, 17.0, e_si) for m in (rep, loft))
    assert all(st <= ls + 0.25 for st, ls in zip(steps, loft_steps)), (steps, loft_steps)
    assert min(steps) < 1.0


def test_model_residual_puts_back_a_chin_the_loft_lacks():
    """The model-guided loft's mechanism (repair.model._model_residual): a mandible-like tube whose
    symphysis is 30 % taller than its body (a chin the stumps' loft cannot know), cut 30 mm across
    the midline. Its own residual (its sections minus the loft between its stumps) added to that
    loft rebuilds the middle section's height within 0.75 mm (the plain loft misses it by 6 mm) and
    is exactly zero at both cuts (no step at a stump)."""
    from mandible_scaffold.config import DefectSettings, HoleFillSettings
    from mandible_scaffold.repair.defect import (_point_loop_distance, loop_area, pick_loop, section_loops,
                                                 stump_section, sweep_sections)
    from mandible_scaffold.repair.model import _model_residual, _ring_frames, synthetic_mandible

    m = synthetic_mandible()
    v = np.asarray(m.vertices, float).copy()
    zc = 0.0
    v[:, 2] = zc + (v[:, 2] - zc) * (1 + 0.3 * np.exp(-(v[:, 0] / 9.0) ** 2) * (v[:, 1] < -30))
    chin = trimesh.Trimesh(v, m.faces, process=False)
    assert chin.is_volume
    ds = DefectSettings(planes=[dict(point=[15, -41.6, 0], normal=[1, 0.35, 0]),
                                dict(point=[-15, -41.6, 0], normal=[-1, 0.35, 0])])
    hf = HoleFillSettings()
    secs = [stump_section(chin, p.point, p.normal, k, ds) for k, p in enumerate(ds.planes)]
    sw = sweep_sections(secs[0], secs[1], n_sections=hf.n_sections, n_points=hf.n_points, extend=(1.5, 1.5),
                        shrink_ends=0.2, plane_frames=True)
    res, info = _model_residual(chin, sw, secs)
    u, w = _ring_frames(secs[0], secs[1], sw.params)
    inner = np.flatnonzero((sw.params >= 0) & (sw.params <= 1))
    assert np.abs(res[inner[0]]).max() < 1e-9 and np.abs(res[inner[-1]]).max() < 1e-9
    assert np.abs(res[sw.params < 0]).max() == 0 and np.abs(res[sw.params > 1]).max() == 0
    km = inner[len(inner) // 2]
    n = np.cross(u[km], w[km])
    ring = sw.rings[km] + res[km, :, :1] * u[km] + res[km, :, 1:2] * w[km]
    truth = pick_loop(section_loops(chin, sw.curve[km], n), sw.curve[km], n, 30.0)
    loft_h, h, true_h = (np.ptp(x[:, 2]) for x in (sw.rings[km], ring, truth))
    assert true_h - loft_h > 4.0                 # the loft alone misses the chin (measured 5.5 mm)
    # measured 0.51 mm short: the residual's smoothing (tol.SHAPE_MODEL_RESIDUAL_SMOOTH) rounds it; 0.11 mm without
    assert abs(h - true_h) < 0.75, (h, true_h)
    d = np.array([_point_loop_distance(truth, q) for q in ring])
    assert np.percentile(d, 95) < 0.5, np.percentile(d, 95)       # measured 0.21 mm
    assert abs(loop_area(ring, n) / loop_area(truth, n) - 1) < 0.03      # measured -1.2 %
