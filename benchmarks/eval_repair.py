"""Evaluate the repair model (paper §3.2) on real mandibles with defects cut on purpose.

Data: the 14 mandible masks in ../shared/data/mandible_masks (seven radiotherapy CTs, each
segmented by an oncologist and a radiographer): TCIA head-and-neck segmentation set of
Nikolov et al., "Clinically applicable segmentation of head and neck anatomy for radiotherapy",
arXiv:1809.04430 (JMIR 2021), CTs from TCIA (Head-Neck Cetuximab, TCGA-HNSC); CC BY 4.0.

For every mask: surface mesh, mid-sagittal plane of the intact mandible, an arch centreline,
then three defects from the anatomy (resection planes placed automatically):
  lateral   a body segment 35 mm long along the arch (25..60 mm from the symphysis), sides alternate
  angle     ramus and angle, a segment with two stumps: a horizontal ramus cut 22 mm above the gonion and a
            vertical body cut in front of it, the first of 20, 25, .. 40 mm in front of the gonion (then the
            ramus cut tilted to rise forwards, 5 deg at a time) where the two cuts meet outside the bone and
            leave the body and the upper ramus apart (angle_cuts)
  midline   the symphysis, 34 mm along the arch centred on the mid-sagittal plane
The defect is cut out (original − region), repaired, and the rebuilt region is compared with the
intact mandible inside the same region: symmetric mean surface distance, HD95 (max of the two
directed 95th percentiles) and the region's volume error. Midline defects are repaired by both
hole-filling methods (loft, poisson) for the comparison.

Phantom (exact ground truth, mandible_scaffold.ct.phantom): left and midline 40 mm defects, head
upright and posed (rotation 5, 0, 10 deg); the defect mandible is meshed from the labels (two
shells: main part and separated stump), repaired with the truth resection planes and compared
with the intact phantom mandible; the automatic plane is compared with the truth mid-sagittal
plane.

Mirror floor (``--floor``, ``--floor-only``): for every cut, the intact mandible's own mirror image
put into the region by the plain reflection across its own plane, and by the rigid map that fits it
best to the truth there. The second uses the answer and ignores the seams; a case off target in
it is the patient's asymmetry, one off target only in the repair is the repair's placement (plane,
stump fit) or a shape difference that shows only where the mirror must meet the stumps.

Withheld bone (``--withheld``, one-stump kinds): the intact mandible's plane refitted with the
region's bone withheld, as the repair must fit it, but on the intact surface (no cut faces). When it
places the substitute where the repair's plane does, the plane error is what the bone left can tell
(the patient's arch in front of the cut is not symmetric about the whole mandible's plane), not the
fit.

Usage:  python benchmarks/eval_repair.py [--cases N | --case NAMES] [--png DIR] [--json OUT] [--phantom full|coarse|none]
                                         [--only KINDS] [--given-plane] [--floor | --floor-only] [--withheld]
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from mandible_scaffold.repair.defect import (defect_region, loop_gaps, section_loops, to_manifold,  # noqa: E402
                                             to_trimesh, unit)
from mandible_scaffold.errors import ScaffoldError  # noqa: E402
from mandible_scaffold.repair.model import repair_model  # noqa: E402
from mandible_scaffold.config import DefectSettings, HoleFillSettings, RepairSettings  # noqa: E402
from mandible_scaffold.repair.symmetry import find_symmetry_plane  # noqa: E402
from mandible_scaffold.ct.volume import load_nrrd  # noqa: E402

MASKS = ROOT.parent / "shared" / "data" / "mandible_masks"


def mask_mesh(path) -> trimesh.Trimesh:
    """Surface of a mask: mandible_scaffold.segmentation.surface.mask_to_mesh when available, else marching cubes."""
    vol = load_nrrd(path)
    try:
        from mandible_scaffold.segmentation.surface import mask_to_mesh  # type: ignore
        mesh = mask_to_mesh(vol.with_data(vol.data > 0))
        if isinstance(mesh, trimesh.Trimesh) and mesh.is_volume:
            return mesh
    except Exception:
        pass
    from skimage.measure import marching_cubes

    m = vol.data > 0
    idx = np.argwhere(m)
    lo, hi = idx.min(0) - 2, idx.max(0) + 3
    lo = np.maximum(lo, 0)
    sub = np.pad(m[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], 1).astype(np.float32)
    v, f, _, _ = marching_cubes(sub, 0.5)
    v = v - 1 + lo
    mesh = trimesh.Trimesh(vol.index_to_world(v), f, process=True)
    comps = mesh.split(only_watertight=True)
    mesh = max(comps, key=lambda c: abs(c.volume))
    if mesh.volume < 0:
        mesh.invert()
    trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=10)
    return mesh


def frame(plane):
    """(e_lr, e_ap, e_si): plane normal (to the left), posterior, superior."""
    e_lr = unit(plane["normal"])
    y = np.array([0.0, 1.0, 0.0])
    e_ap = unit(y - (y @ e_lr) * e_lr)
    return e_lr, e_ap, np.cross(e_lr, e_ap)


def arch_centreline(mesh, plane):
    """Arch centreline by polar binning of surface points about a centre behind the chin.

    Returns arc length s (0 at the mid-sagittal plane, + to the left), points (n, 3), tangents.
    """
    e_lr, e_ap, e_si = frame(plane)
    p0 = np.asarray(plane["point"])
    pts, _ = trimesh.sample.sample_surface(mesh, 60000, seed=0)
    q = pts - p0
    a, b = q @ e_lr, q @ e_ap
    b_chin = np.percentile(b, 0.5)
    b_o = b_chin + 40.0
    phi = np.degrees(np.arctan2(a, b_o - b))
    bins = np.arange(-100, 101, 4)
    cents, angs = [], []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (phi >= lo) & (phi < hi)
        if sel.sum() > 50:
            cents.append(pts[sel].mean(axis=0))
            angs.append(0.5 * (lo + hi))
    c = np.asarray(cents)
    # smooth
    k = np.array([1, 2, 3, 2, 1], float)
    k /= k.sum()
    cs = np.stack([np.convolve(np.pad(c[:, j], 2, mode="edge"), k, mode="valid") for j in range(3)], 1)
    seg = np.linalg.norm(np.diff(cs, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    # zero at the mid-sagittal plane
    d = (cs - p0) @ e_lr
    i = int(np.argmin(np.abs(d)))
    s = s - s[i]
    if np.mean(d[s > 0]) < 0:
        s = -s
    order = np.argsort(s)
    s, cs = s[order], cs[order]
    tan = unit(np.gradient(cs, s, axis=0))
    return s, cs, tan


def at(s, cs, tan, s0):
    p = np.stack([np.interp(s0, s, cs[:, j]) for j in range(3)])
    t = unit(np.stack([np.interp(s0, s, tan[:, j]) for j in range(3)]))
    return p, t


def section_centroid(mesh, origin, normal, near):
    loops = section_loops(mesh, origin, normal)
    if not loops:
        return None
    cents = [lp.mean(axis=0) for lp in loops]
    k = int(np.argmin([np.linalg.norm(c - near) for c in cents]))
    return cents[k]


def gonion(mesh, plane, side_sign):
    """The most posterior-inferior point of the mandible on one side, LPS mm."""
    e_lr, e_ap, e_si = frame(plane)
    v = mesh.vertices - np.asarray(plane["point"])
    side = side_sign * (v @ e_lr) > 15
    score = (v @ e_ap) - (v @ e_si)
    return mesh.vertices[np.flatnonzero(side)[np.argmax(score[side])]]


def angle_cuts(mesh, plane, side_sign, g, ramus_mm: float = 22.0):
    """Two resection planes (DefectSettings dict) that cut out the angle as a segment, and where they
    lie (body_cut_mm, ramus_tilt_deg); (None, None) when no such pair is found.

    A ramus cut ``ramus_mm`` (22) mm above the gonion ``g`` and a body cut 20 mm in front of it meet inside the bone
    on most mandibles (the body's cut face reaches above the ramus cut, the ramus is wider than
    20 mm): the library refuses them, and a notch is no segmental resection. The body cut moves
    forwards in 5 mm steps to 40 mm, then the ramus cut tilts to rise forwards, until the region
    leaves two stumps (the body and the upper ramus, each over 500 mm^3).
    """
    e_lr, e_ap, e_si = frame(plane)
    ramus_o = g + ramus_mm * e_si - 6.0 * e_ap
    om = to_manifold(mesh, "intact")
    body = {d: section_centroid(mesh, g - d * e_ap + 8.0 * e_si, e_ap, g - d * e_ap + 8.0 * e_si)
            for d in (20.0, 25.0, 30.0, 35.0, 40.0)}
    for tilt in range(0, 46, 5):
        n_ramus = unit(e_si + np.tan(np.radians(tilt)) * e_ap)
        ramus_c = section_centroid(mesh, ramus_o, n_ramus, ramus_o)
        for d_body, body_c in body.items():
            if body_c is None or ramus_c is None:
                continue
            d = dict(planes=[dict(point=body_c.tolist(), normal=e_ap.tolist()),
                             dict(point=ramus_c.tolist(), normal=n_ramus.tolist())],
                     side="left" if side_sign > 0 else "right")
            try:
                region = defect_region(mesh, DefectSettings(**d))
            except (ScaffoldError, ValueError):
                continue   # the cuts meet inside the bone, or lie too close together (pydantic's ValueError)
            stumps = [c.volume() for c in (om - region.manifold).decompose()]
            if sum(v > 500.0 for v in stumps) >= 2:
                return d, dict(body_cut_mm=d_body, ramus_tilt_deg=float(tilt))
    return None, None


def defects_for(mesh, plane, side_sign):
    """DefectSettings dicts by kind (lateral, angle, midline, half, ramus), and ``angle_cut``: where
    the angle's cuts came to lie (:func:`angle_cuts`).

    Lateral and midline cuts are vertical osteotomies: the plane normal is the arch tangent
    projected onto the axial plane of the mandible (a centreline rising into the ramus would
    otherwise tilt the posterior cut of a lateral defect by 35-65 deg).
    """
    s, cs, tan = arch_centreline(mesh, plane)
    e_si = frame(plane)[2]
    tan = unit(tan - (tan @ e_si)[:, None] * e_si)
    out = {}
    pa, ta = at(s, cs, tan, side_sign * 25.0)
    pb, tb = at(s, cs, tan, side_sign * 60.0)
    out["lateral"] = dict(planes=[dict(point=pa.tolist(), normal=ta.tolist()),
                                  dict(point=pb.tolist(), normal=tb.tolist())],
                          side="left" if side_sign > 0 else "right")
    pa, ta = at(s, cs, tan, -17.0)
    pb, tb = at(s, cs, tan, 17.0)
    out["midline"] = dict(planes=[dict(point=pa.tolist(), normal=ta.tolist()),
                                  dict(point=pb.tolist(), normal=tb.tolist())], side="midline")
    e_lr, e_ap, e_si = frame(plane)
    g = gonion(mesh, plane, side_sign)
    ramus_o = g + 22.0 * e_si - 6.0 * e_ap
    ramus_c = section_centroid(mesh, ramus_o, e_si, ramus_o)
    angle, where = angle_cuts(mesh, plane, side_sign, g)
    if angle is not None:
        out["angle"], out["angle_cut"] = angle, where
    # one stump: the whole half behind a vertical body cut 25 mm from the symphysis ...
    pa, ta = at(s, cs, tan, side_sign * 25.0)
    out["half"] = dict(planes=[dict(point=pa.tolist(), normal=ta.tolist())],
                       side="left" if side_sign > 0 else "right")
    # ... and ramus + condyle above a horizontal ramus cut 22 mm above the gonion
    if ramus_c is not None:
        out["ramus"] = dict(planes=[dict(point=ramus_c.tolist(), normal=e_si.tolist())],
                            side="left" if side_sign > 0 else "right")
    return out


ONE_STUMP = ("half", "ramus")


def condyle_head(mesh, plane, side_sign, radius=6.0):
    """Vertices of the condylar head on one side (within ``radius`` mm of its most superior-posterior
    point), LPS mm."""
    e_lr, e_ap, e_si = frame(plane)
    v = mesh.vertices
    side = side_sign * ((v - np.asarray(plane["point"])) @ e_lr) > 20
    score = v @ e_si + 0.5 * (v @ e_ap)
    top = v[np.flatnonzero(side)[np.argmax(score[side])]]
    return v[side & (np.linalg.norm(v - top, axis=1) < radius)]


def head_distance(head, mesh):
    """Mean distance (mm) from condylar head points to a mesh's surface: 0 when the mesh holds that head."""
    from trimesh.proximity import closest_point

    return float(np.mean(closest_point(mesh, head)[1]))


def condyle_centre(mesh, plane, side_sign):
    """Centre of the condylar head on one side: vertices within 6 mm of the most superior-posterior
    point of that side (the condyle, not the coronoid, which lies in front), LPS mm."""
    e_lr, e_ap, e_si = frame(plane)
    v = mesh.vertices
    d = (v - np.asarray(plane["point"])) @ e_lr
    side = side_sign * d > 20
    score = v @ e_si + 0.5 * (v @ e_ap)
    top = v[np.flatnonzero(side)[np.argmax(score[side])]]
    return v[side & (np.linalg.norm(v - top, axis=1) < 6.0)].mean(axis=0)


def border_step(repair, intact, ds, plane, kind, half_width=3.0):
    """Step of the lower border (half) or posterior border (ramus) across the seam: the change of
    that border's height from ``half_width`` mm before to ``half_width`` mm after the cut, repair
    minus intact, mm. Over 3 mm it also counts where the mirrored bone simply differs from the
    patient's beyond the cut; over 1 mm (``seam_jump_mm``) it is the repair's own discontinuity."""
    e_lr, e_ap, e_si = frame(plane)
    rp = ds.planes[0]
    p, n = np.asarray(rp.point, float), unit(rp.normal)
    axis = -e_si if kind == "half" else e_ap

    def extreme(mesh, off):
        loops = section_loops(mesh, p + off * n, n)
        if not loops:
            return None
        lp = min(loops, key=lambda lp: np.linalg.norm(lp.mean(axis=0) - p))
        return float(np.max(lp @ axis))

    vals = [extreme(m, o) for m in (repair, intact) for o in (-half_width, half_width)]
    if any(x is None for x in vals):
        return float("nan")
    return abs((vals[1] - vals[0]) - (vals[3] - vals[2]))


def surface_metrics(repair, intact, region, n=4000):
    """Symmetric surface distances inside the region and the region's volume error."""
    from trimesh.proximity import closest_point

    def pts_in(mesh):
        p, _ = trimesh.sample.sample_surface(mesh, 60000, seed=3)
        p = p[region.contains(p)]
        return p[:n]

    a = pts_in(repair)
    b = pts_in(intact)
    da = closest_point(intact, a)[1]
    db = closest_point(repair, b)[1]
    gt = to_manifold(intact, "intact") ^ region.manifold
    rp = to_manifold(repair, "repair") ^ region.manifold
    return {"mean_mm": float(np.mean(np.r_[da, db])),
            "hd95_mm": float(max(np.percentile(da, 95), np.percentile(db, 95))),
            "max_mm": float(max(da.max(), db.max())),
            "vol_err_pct": float(100 * (rp.volume() - gt.volume()) / gt.volume()),
            "gt_volume_mm3": float(gt.volume())}


def _symphysis_loop(mesh, plane):
    """The mid-sagittal section of the symphysis: of the loops of ``mesh`` in the plane, the one
    reaching furthest forward (-e_ap), (m, 3) LPS mm; None when the plane misses the bone."""
    e_ap = frame(plane)[1]
    loops = section_loops(mesh, np.asarray(plane["point"], float), frame(plane)[0])
    return min(loops, key=lambda lp: float(np.min(lp @ e_ap))) if loops else None


def _lower_border(mesh, p, n, e_si, reach_mm: float = 25.0) -> float:
    """Height (along ``e_si``, mm) of the lowest point of the section of ``mesh`` in the plane (p, n):
    of the loops centred within ``reach_mm`` of ``p`` the largest (the body, not a tooth crown cut
    apart from it nor the other side of the arch); NaN when there is none."""
    lp = _body_loop(mesh, p, n, reach_mm)
    return float("nan") if lp is None else float(np.min(lp @ e_si))


def _body_loop(mesh, p, n, reach_mm: float = 25.0):
    """Of the loops of ``mesh`` in the plane (p, n) centred within ``reach_mm`` of ``p``, the largest
    (the body, not a tooth crown cut apart from it nor the other side of the arch); None if none."""
    from mandible_scaffold.repair.defect import loop_area

    loops = [q for q in section_loops(mesh, p, n) if np.linalg.norm(q.mean(axis=0) - p) < reach_mm]
    return max(loops, key=lambda q: loop_area(q, n)) if loops else None


def shape_measures(repair, intact, plane, arch_, s_lo: float, s_hi: float, step_mm: float = 1.0) -> dict:
    """Measures that see the shape of a midline repair (issue 27, item 4), each repair against intact.

    ``symphysis_height_err_mm``: the symphysis's height in the mid-sagittal section (extent along
    the plane's superior direction e_si); ``chin_projection_err_mm``: its most anterior point along
    the plane's forward direction (-e_ap), signed (+: the repair's chin lies further forward);
    ``lower_border_dev_max_mm``: the largest difference of the lower border's height (lowest point
    of the vertical section normal to the arch) over arc lengths ``s_lo`` .. ``s_hi`` (mm from the
    midline, the gap and 5 mm of each stump), and ``lower_border_step_mm`` the largest change of that
    difference from one section to the next ``step_mm`` further (a step or kink of the border).
    ``arch_``: (s, points, tangents) of the intact mandible's centreline, tangents in the axial plane."""
    e_lr, e_ap, e_si = frame(plane)
    out = {}
    a, b = _symphysis_loop(repair, plane), _symphysis_loop(intact, plane)
    if a is None or b is None:
        out.update(symphysis_height_err_mm=float("nan"), chin_projection_err_mm=float("nan"))
    else:
        out["symphysis_height_mm"] = float(np.ptp(b @ e_si))
        out["symphysis_height_err_mm"] = float(np.ptp(a @ e_si) - np.ptp(b @ e_si))
        out["chin_projection_err_mm"] = float(np.max(a @ -e_ap) - np.max(b @ -e_ap))
    s, cs, tan = arch_
    diffs = []
    for s0 in np.arange(s_lo, s_hi + 1e-9, step_mm):
        p, t = at(s, cs, tan, s0)
        diffs.append(_lower_border(repair, p, t, e_si) - _lower_border(intact, p, t, e_si))
    d = np.asarray(diffs)
    good = np.isfinite(d)
    out["lower_border_dev_max_mm"] = float(np.max(np.abs(d[good]))) if good.any() else float("nan")
    dd = np.abs(np.diff(d))
    out["lower_border_step_mm"] = float(np.nanmax(dd)) if np.isfinite(dd).any() else float("nan")
    out["lower_border_sections_missed"] = int((~good).sum())
    return out


def mirror_floor(intact, region, plane0, overlap_mm=1.0):
    """What a mirror can do at best here: {label: metrics} for the intact mandible's own mirror
    image put into the region (a) by the plain reflection across the intact mandible's plane and
    (b) moved by the rigid map that fits it best to the truth inside the region (trimmed
    point-to-plane ICP onto the intact surface there). (b) uses the answer and ignores the seams
    (it may leave a step at a stump): no rigid placement of the mirrored bone does much better
    inside the region, so a case off target in (b) is the patient's asymmetry. A case on target in
    (b) but not in the repair is placement, or a shape difference that only shows at the seams
    (a repair that meets both stumps cannot always take (b)'s pose)."""
    from scipy.spatial import cKDTree

    from mandible_scaffold.repair.model import transform_mesh
    from mandible_scaffold.repair.symmetry import trimmed_icp

    M = np.asarray(plane0["transform"], float)
    tp, fi = trimesh.sample.sample_surface_even(intact, 40000, seed=5)
    tn = intact.face_normals[fi]
    near = region.contains(tp, margin=2.0)
    mir = transform_mesh(intact, M)
    sp, _ = trimesh.sample.sample_surface_even(mir, 40000, seed=6)
    sp = sp[region.contains(sp, margin=2.0)]
    T, _ = trimmed_icp(sp, cKDTree(tp[near]), tp[near], tn[near], trim=0.9, iters=80)
    A = to_manifold(intact, "intact") - region.manifold
    grown = region.grown(overlap_mm)
    out = {}
    for label, Mx in (("plain-reflection", M), ("best-rigid", T @ M)):
        B = to_manifold(transform_mesh(intact, Mx), "mirror") ^ grown
        U = A + B
        shells = U.decompose()
        rep = to_trimesh(max(shells, key=lambda m: m.volume()))
        out[label] = surface_metrics(rep, intact, region)
    return out


def placement_mm(intact, region, M0, M, n=20000):
    """(mean, 95th percentile) mm between where ``M`` and ``M0`` (4x4 improper maps) put the bone that
    becomes the substitute: the healthy bone whose image under ``M0`` lands in the region."""
    P, _ = trimesh.sample.sample_surface_even(intact, n, seed=1)
    P = P[region.contains(P)]
    H = (np.linalg.inv(M0) @ np.c_[P, np.ones(len(P))].T).T[:, :3]
    d = np.linalg.norm(H @ M[:3, :3].T + M[:3, 3] - P, axis=1)
    return float(d.mean()), float(np.percentile(d, 95))


def withheld_plane(intact, region, plane0, M_repair):
    """The plane fitted to the *intact* mandible with the region's bone withheld (the same exclusion
    as the repair's fit, but no cut faces): its angle to the intact mandible's plane and the placement
    of the substitute (:func:`placement_mm`) by it and by the repair's own plane. When the two
    placements agree, the repair's plane error is what the bone left can tell, not the cut mesh or
    the fit."""
    p = find_symmetry_plane(intact, exclude=region)
    M0 = np.asarray(plane0["transform"], float)
    mw = placement_mm(intact, region, M0, np.asarray(p["transform"], float))
    mr = placement_mm(intact, region, M0, np.asarray(M_repair, float))
    return dict(plane_withheld_deg=plane_angle_deg(p["normal"], plane0["normal"]),
                placement_withheld_mm=mw[0], placement_withheld_p95_mm=mw[1],
                placement_mm=mr[0], placement_p95_mm=mr[1])


def render(meshes, titles, path, region=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    views = ((0, -90), (90, -90))
    fig = plt.figure(figsize=(9, 3.6 * len(meshes)))
    light = unit(np.array([0.3, -0.8, 0.5]))
    lo, hi = meshes[0].bounds
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    for i, m in enumerate(meshes):
        for j, (el, az) in enumerate(views):
            ax = fig.add_subplot(len(meshes), 2, 2 * i + j + 1, projection="3d")
            f = m.faces
            if len(f) > 50000:
                f = f[np.random.default_rng(0).choice(len(f), 50000, replace=False)]
            tri = m.vertices[f]
            nrm = unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) + 1e-12)
            sh = 0.25 + 0.75 * np.clip(nrm @ light, 0, 1)
            ax.add_collection3d(Poly3DCollection(tri, facecolors=np.array([0.85, 0.79, 0.64]) * sh[:, None],
                                                 edgecolor="none"))
            if region is not None and i == 0:
                rt = region.vertices[region.faces]
                ax.add_collection3d(Poly3DCollection(rt, facecolors=(1, 0, 0, 0.2), edgecolor="none"))
            ax.set_xlim(c[0] - r, c[0] + r); ax.set_ylim(c[1] - r, c[1] + r); ax.set_zlim(c[2] - r, c[2] + r)
            ax.view_init(el, az)
            ax.set_axis_off()
            ax.set_title(f"{titles[i]} ({'front' if el == 0 else 'top'})", fontsize=8)
    plt.tight_layout()
    fig.savefig(path, dpi=75)
    plt.close(fig)


# --------------------------------------------------------------------------- phantom (exact truth)

PHANTOM_GRIDS = {"full": dict(shape=(512, 512, 124), pixel_spacing_mm=0.4, slice_spacing_mm=1.0),
                 "coarse": dict(shape=(256, 256, 124), pixel_spacing_mm=0.8, slice_spacing_mm=1.0)}
PHANTOM_CASES = (("phantom_left40", "left", (0.0, 0.0, 0.0)),
                 ("phantom_midline40", "midline", (0.0, 0.0, 0.0)),
                 ("phantom_left40_pose", "left", (5.0, 0.0, 10.0)),
                 ("phantom_midline40_pose", "midline", (5.0, 0.0, 10.0)))


def phantom_meshes(ph):
    """(defect mandible mesh, intact mandible mesh) of a phantom, from its labels.

    The defect mandible is {mandible, lower teeth} minus the defect mask: a segmental defect
    leaves two shells (the main part and the separated stump), both kept.
    """
    from mandible_scaffold.ct.phantom import LOWER_TEETH, MANDIBLE
    from mandible_scaffold.segmentation.surface import mask_to_mesh

    lab = ph.labels.data
    bone = ((lab == MANDIBLE) | (lab == LOWER_TEETH)) & ~np.asarray(ph.defect_mask.data, bool)
    return mask_to_mesh(ph.labels.with_data(bone)), mask_to_mesh(ph.intact_mandible)


def plane_angle_deg(n1, n2) -> float:
    return float(np.degrees(np.arccos(min(1.0, abs(float(np.dot(unit(n1), unit(n2))))))))


def eval_phantom(grid: str, png: str):
    """Repair of phantom defects with the truth resection planes; truth: the intact phantom mandible."""
    from mandible_scaffold.config import PhantomDefect, PhantomSettings
    from mandible_scaffold.ct.phantom import make_phantom

    rows = []
    for name, side, rot in PHANTOM_CASES:
        t0 = time.time()
        ph = make_phantom(PhantomSettings(defect=PhantomDefect(side=side, length_mm=40), rotation_deg=rot,
                                          **PHANTOM_GRIDS[grid]))
        cut, intact = phantom_meshes(ph)
        n_shells = len(cut.split(only_watertight=False))
        truth = ph.truth
        planes = [dict(point=p["point"], normal=p["normal"]) for p in truth["defect"]["resection_planes"]]
        ds = DefectSettings(planes=planes, side=side)
        tplane = truth["mid_sagittal_plane"]
        region = defect_region(intact, ds, tplane)
        t1 = time.time()
        try:
            rep, mir, rpt = repair_model(cut, ds, RepairSettings())
            met = surface_metrics(rep, intact, region)
            intact_plane = find_symmetry_plane(intact)
            row = dict(case=f"{name}_{grid}", defect="lateral" if side != "midline" else "midline",
                       method=rpt["method"] + ("/" + rpt["hole_fill_method"] if "hole_fill_method" in rpt else ""),
                       position=rpt["position"], plane_rms=rpt["plane"]["rms_mm"],
                       plane_dev_deg=plane_angle_deg(rpt["plane"]["normal"], tplane["normal"]),
                       intact_plane_dev_deg=plane_angle_deg(intact_plane["normal"], tplane["normal"]),
                       original_shells=n_shells, seconds=time.time() - t1, phantom_seconds=t1 - t0, **met)
            render([cut, mir, rep, intact], ["cut + region", "mirror", "repair", "intact"],
                   Path(png) / f"eval_{name}_{grid}.png", region=region.mesh)
        except ScaffoldError as e:
            row = dict(case=f"{name}_{grid}", defect=side, method="", error=str(e)[:160])
        rows.append(row)
        print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=0, help="only the first N masks (0: all)")
    ap.add_argument("--case", default="", help="comma list: only masks whose name contains one of these "
                                               "(each keeps its side: sides alternate over the sorted masks)")
    ap.add_argument("--only", default="", help="comma list of defect kinds")
    ap.add_argument("--png", default="/tmp/repair_png")
    ap.add_argument("--json", default="")
    ap.add_argument("--phantom", choices=["full", "coarse", "none"], default="full",
                    help="phantom cases (exact truth) on the default 0.4 mm grid, a 0.8 mm grid, or none")
    ap.add_argument("--masks", action=argparse.BooleanOptionalAction, default=True,
                    help="evaluate the real masks (default) or only the phantom")
    ap.add_argument("--fit", choices=["warp", "rigid", "none"], default="rigid",
                    help="repair.fit of the mirrored segment (lateral and angle cuts)")
    ap.add_argument("--given-plane", action="store_true",
                    help="one-stump kinds: also repair with the intact mandible's plane given (repair.plane), "
                         "method 'mirror/given-plane': an oracle standing for a plane taken from the skull")
    ap.add_argument("--floor", action="store_true",
                    help="also the mirror floor (mirror_floor): the intact mandible's mirror image by its own plane, "
                         "and placed by its best rigid fit to the truth; methods 'floor/...'")
    ap.add_argument("--floor-only", action="store_true", help="only the mirror floor, no repair")
    ap.add_argument("--withheld", action="store_true",
                    help="one-stump kinds: also the plane of the intact mandible fitted with the region's bone "
                         "withheld (withheld_plane), and where it and the repair's plane place the substitute")
    ap.add_argument("--shape-model-plane", choices=["off", "auto", "on"], default="auto",
                    help="one-stump kinds: repair.symmetry.shape_model (the shape model's plane combined with the "
                         "arch's, by a model without the patient as for --shape-model); off: the arch's plane alone")
    ap.add_argument("--shape-model", action="store_true",
                    help="midline: also repair with repair.hole_fill.method shape_model, by a model built without the "
                         "patient (both annotators, both mirror images) from the correspondences cached under "
                         "benchmarks/out/shape_model (python -m mandible_scaffold.repair.shape_model build ../shared/data "
                         "--cache benchmarks/out/shape_model)")
    ap.add_argument("--poisson-cases", type=int, default=4,
                    help="compare the poisson hole filling on the first N masks only (it is slow)")
    ap.add_argument("--open-midline", default="", help="only the BoneReconstructionPlanner-like case of issue 27 on this "
                                                        "mask (e.g. oncologist_0522c0519): 45 mm midline cut, open mesh")
    ap.add_argument("--skip-loft", action="store_true", help="midline: not the loft (with --shape-model: only the model)")
    ap.add_argument("--midline-widths", default="", help="comma list of midline cut widths, mm of arch centred on the "
                                                          "mid-sagittal plane (e.g. 30,35,40,45; default: the one 34 mm cut)")
    ap.add_argument("--shape-model-fit", choices=["modes", "mean", "atlas"], default="modes",
                    help="with --shape-model: repair.hole_fill.shape_model_fit (modes: fitted; mean: the mean shape "
                         "posed and scaled, no modes)")
    ap.add_argument("--annotator-floor", action="store_true",
                    help="midline: only the ground truth's own agreement: each mask's other annotator taken as the "
                         "'repair' over the same gaps (--midline-widths, default 30,35,40,45), the same measures")
    args = ap.parse_args(argv)
    if args.annotator_floor:
        rows = annotator_floor([float(w) for w in (args.midline_widths or "30,35,40,45").split(",") if w])
        print_shape_table(rows)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0
    if args.open_midline:
        rows = open_midline_case(args.open_midline, png=args.png)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0
    files = sorted(glob.glob(str(MASKS / "*.nrrd"))) if args.masks else []
    if not files and args.masks:
        print(f"no masks in {MASKS}: only the phantom is evaluated")
    if args.cases:
        files = files[: args.cases]
    kinds = args.only.split(",") if args.only else ["lateral", "angle", "midline", "half", "ramus"]
    Path(args.png).mkdir(parents=True, exist_ok=True)
    rows = eval_phantom(args.phantom, args.png) if args.phantom != "none" else []
    wanted = [w for w in args.case.split(",") if w]
    for ci, f in enumerate(files):
        name = Path(f).stem.replace("validation_", "")
        if wanted and not any(w in name for w in wanted):
            continue
        t0 = time.time()
        intact = mask_mesh(f)
        plane0 = find_symmetry_plane(intact)
        sign = 1 if ci % 2 == 0 else -1
        defs = defects_for(intact, plane0, sign)
        s_arch, c_arch, t_arch = arch_centreline(intact, plane0)
        e_si0 = frame(plane0)[2]
        arch_ = (s_arch, c_arch, unit(t_arch - (t_arch @ e_si0)[:, None] * e_si0))
        print(f"# {name}: {len(intact.faces)} faces, {intact.volume / 1000:.1f} cm3, plane rms "
              f"{plane0['rms_mm']:.2f} mm, inliers {plane0['inlier_fraction']:.2f} ({time.time() - t0:.0f} s)",
              flush=True)
        for kind, key, width in midline_jobs(kinds, args.midline_widths, defs, arch_):
            if key not in defs:
                rows.append(dict(case=name, defect=kind, error="could not place the planes"))
                continue
            variants = [("mirror", None)]
            if kind == "midline":
                variants = ([] if args.skip_loft else [("loft", "loft")]) + (
                    [("poisson", "poisson")] if ci < args.poisson_cases else [])
                if args.shape_model:
                    loo_shape_model(name)
                    loo_atlas(name)
                    variants.append(("shape_model", "shape_model"))
            if kind in ONE_STUMP and args.given_plane:
                variants.append(("given-plane", None))
            if kind in ONE_STUMP and args.shape_model_plane != "off":
                loo_shape_model(name)    # the plane's shape-model source, without the patient
            try:
                ds = DefectSettings(**defs[key])
                region = defect_region(intact, ds, plane0)
                cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)
            except ScaffoldError as e:
                rows.append(dict(case=name, defect=kind, error=str(e)[:120]))
                print(rows[-1], flush=True)
                continue
            if args.floor or args.floor_only:
                t1 = time.time()
                for label, met in mirror_floor(intact, region, plane0).items():
                    rows.append(dict(case=name, defect=kind, method=f"floor/{label}", position=0,
                                     plane_rms=float("nan"), plane_dev_deg=0.0, seconds=time.time() - t1, **met))
                    print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in rows[-1].items()}, flush=True)
                if args.floor_only:
                    continue
            for label, hf in variants:
                t1 = time.time()
                try:
                    sym = {"shape_model": args.shape_model_plane}
                    hfs = HoleFillSettings(method=hf, shape_model_fit=args.shape_model_fit) if hf else None
                    rs = RepairSettings(hole_fill=hfs, fit=args.fit, symmetry=sym) if hf else \
                        RepairSettings(fit=args.fit, symmetry=sym)
                    if label == "given-plane":
                        rs = RepairSettings(fit=args.fit, plane={"point": plane0["point"], "normal": plane0["normal"]})
                    rep, mir, rpt = repair_model(cut, ds, rs)
                    met = surface_metrics(rep, intact, region)
                    ang = np.degrees(np.arccos(min(1.0, abs(np.dot(rpt["plane"]["normal"], plane0["normal"])))))
                    row = dict(case=name, defect=kind, method=rpt["method"] + ("/" + hf if hf else "") + (
                               "/given-plane" if label == "given-plane" else ""),
                               position=rpt["position"], plane_rms=rpt["plane"].get("rms_mm", float("nan")),
                               plane_dev_deg=float(ang), seconds=time.time() - t1, **met)
                    if f"{kind}_cut" in defs:
                        row["cut"] = defs[f"{kind}_cut"]
                    row.update(confidence=rpt["plane"].get("confidence"),
                               stump_misfit_mm=rpt.get("stump_misfit_mm") if rpt.get("stump_misfit_mm") is not None
                               else float("nan"),
                               branch_margin_mm=(rpt.get("branch") or {}).get("margin_mm"),
                               self_intersecting_faces=rpt.get("self_intersecting_faces"))
                    unc = rpt["plane"].get("uncertainty") or {}
                    row["section_diff_mm"] = unc.get("section_difference_mm")
                    row.update(plane_spread_mm=unc.get("plane_spread_mm"), plane_spread_p95_mm=unc.get(
                        "plane_spread_p95_mm"), predicted_error_mm=unc.get("predicted_error_mm"),
                        jackknife_deg=rpt["plane"].get("jackknife_deg"),
                        warnings=[w["code"] for w in rpt["plane"].get("warnings") or []])
                    if kind in ONE_STUMP:
                        ref = np.asarray(plane0["transform"])
                        healthy = condyle_centre(intact, plane0, -sign)
                        plain = ref[:3, :3] @ healthy + ref[:3, 3]
                        own = np.asarray(rpt["plane"]["transform"])    # the repair's own plain reflection
                        rebuilt = condyle_centre(rep, plane0, sign)
                        head = condyle_head(cut, plane0, -sign)
                        row.update(condyle_plain_mm=head_distance(head @ own[:3, :3].T + own[:3, 3], rep),
                                   condyle_truth_mm=head_distance(condyle_head(intact, plane0, sign), rep),
                                   condyle_err_mm=float(np.linalg.norm(rebuilt - plain)),
                                   condyle_natural_mm=float(np.linalg.norm(condyle_centre(intact, plane0, sign) - plain)),
                                   condyle_intact_mm=_condyle_to_intact(rep, intact, plane0, ds.side),
                                   condyle_floor_mm=_condyle_floor(intact, plane0, ds.side),
                                   **_source_rows(rpt["plane"], plane0),
                                   seam_step_mm=border_step(rep, intact, ds, plane0, kind),
                                   seam_jump_mm=border_step(rep, intact, ds, plane0, kind, half_width=1.0))
                        if args.withheld and label != "given-plane":
                            row.update(withheld_plane(intact, region, plane0, rpt["plane"]["transform"]))
                    if kind == "midline":    # the gap (+-17 mm of arch by default) and 5 mm of each stump
                        half = 17.0 if width is None else width / 2
                        row.update(width_mm=2 * half, **shape_measures(rep, intact, plane0, arch_, -half - 5.0, half + 5.0),
                                   stump_steps_mm=stump_steps(rep, intact, arch_, half, e_si0),
                                   seam_steps=seam_steps(rep, intact, arch_, half),
                                   mirror_cover=[k for k, g in enumerate(rpt.get("gap_planes") or [])
                                                 if g["mirror_covered"]],
                                   mirror_depth_mm=[g.get("mirror_depth_mm") for g in rpt.get("gap_planes") or []])
                        if "shape_model" in rpt:
                            smr = rpt["shape_model"]
                            row.update(fit_seconds=smr.get("seconds", smr.get("atlas_seconds")),
                                       fit_rms_mm=smr.get("rms_mm"), fit_mahalanobis=smr.get("mahalanobis"),
                                       residual_max_mm=smr.get("residual_max_mm"), atlas_shapes=smr.get("atlas_shapes"),
                                       atlas_skipped=len(smr.get("atlas_skipped") or []),
                                       unfold_attempts=smr.get("unfold_attempts"),
                                       cut_face_used=smr.get("cut_face_used"), cut_face_offset_mm=smr.get("cut_face_offset_mm"))
                    if wanted or ci < 2 or kind == "midline":   # masks asked for by name and every midline: always
                        render([cut, mir, rep, intact], ["cut + region", "mirror", f"repair ({label})", "intact"],
                               Path(args.png) / f"eval_{name}_{key}_{label}.png", region=region.mesh)
                except ScaffoldError as e:
                    row = dict(case=name, defect=kind, method=label, error=str(e)[:160])
                rows.append(row)
                print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    # table
    print("\n| case | defect | method | pos | mean mm | HD95 mm | vol err % | plane rms | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['case']} | {r['defect']} | {r.get('method', '')} | error: {r['error'][:80]} |")
        else:
            print(f"| {r['case']} | {r['defect']} | {r['method']} | {r['position']} | {r['mean_mm']:.2f} | "
                  f"{r['hd95_mm']:.2f} | {r['vol_err_pct']:+.1f} | {r['plane_rms']:.2f} | {r['seconds']:.0f} |")
    print("\nsummary (median over cases; targets: lateral mirror mean <= 1.0, HD95 <= 2.5; "
          "midline hole fill mean <= 1.5, HD95 <= 3.5):")
    for r in rows:
        if r["case"].startswith("phantom") and "error" not in r:
            print(f"  {r['case']:30s} mean {r['mean_mm']:.3f} HD95 {r['hd95_mm']:.3f} vol err "
                  f"{r['vol_err_pct']:+.2f} %  plane {r['plane_dev_deg']:.3f} deg (intact: "
                  f"{r['intact_plane_dev_deg']:.3f} deg)  original shells {r['original_shells']}  "
                  f"(targets: lateral mean <= 0.3 mm, plane <= 1 deg)")
    real = [r for r in rows if not r["case"].startswith("phantom")]
    for kind in kinds:
        for meth in sorted({r.get("method") for r in real if r["defect"] == kind and "error" not in r}):
            sel = [r for r in real if r["defect"] == kind and r.get("method") == meth and "error" not in r]
            if sel:
                print(f"  {kind:8s} {meth:22s} n={len(sel):2d}  mean {np.median([r['mean_mm'] for r in sel]):.2f} "
                      f"(max {max(r['mean_mm'] for r in sel):.2f})  HD95 {np.median([r['hd95_mm'] for r in sel]):.2f} "
                      f"(max {max(r['hd95_mm'] for r in sel):.2f})  |vol err| "
                      f"{np.median([abs(r['vol_err_pct']) for r in sel]):.1f} %")
        nerr = sum(1 for r in real if r["defect"] == kind and "error" in r)
        if nerr:
            print(f"  {kind:8s} errors: {nerr}")
    print_kind_table(real, kinds)
    if "midline" in kinds:
        print_shape_table(real)
    if args.withheld:
        print_withheld(real)
    if any(k in ONE_STUMP for k in kinds):
        print_stump_table(real)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


def midline_planes(arch_, half: float) -> list[dict]:
    """Vertical cuts at +-``half`` mm of arch from the mid-sagittal plane, normals along the axial arch
    tangent (as :func:`defects_for` places the midline cut): defect.planes dicts."""
    return [dict(zip(("point", "normal"), (x.tolist() for x in at(*arch_, s0)))) for s0 in (-half, half)]


def midline_jobs(kinds, widths: str, defs: dict, arch_):
    """(kind, key into ``defs``, width mm or None) to run: every kind as it is, the midline once per width
    of ``widths`` (comma list, mm of arch centred on the mid-sagittal plane: vertical cuts at +-width/2,
    normals along the axial arch tangent as in :func:`defects_for`), their planes added to ``defs``."""
    out = []
    for kind in kinds:
        if kind != "midline" or not widths:
            out.append((kind, kind, None))
            continue
        for w in (float(x) for x in widths.split(",") if x):
            key = f"midline_{w:g}mm"
            defs[key] = dict(planes=midline_planes(arch_, w / 2), side="midline")
            out.append((kind, key, w))
    return out


def loo_shape_model(name: str) -> Path:
    """The shape model without this mask's patient (leave-one-patient-out: both annotators and the
    mirror images; 0522c0727a and b count as one), built from the cached correspondences and made the
    one the repair loads (``shape_model.MODEL_FILE``)."""
    from mandible_scaffold.repair import shape_model as sm

    case = name.split("_", 1)[1]
    patient = "nikolov_" + case.rstrip("ab")
    cache = ROOT / "benchmarks" / "out" / "shape_model"
    out = cache / f"loo_{patient}.npz"
    if not out.exists():
        _, info = sm.build_model(ROOT.parent / "shared" / "data", out, cache, exclude_patients=(patient,),
                                 cached_only=True)
        print(f"# shape model without {patient}: {info['shapes']} shapes, {info['modes']} modes", flush=True)
    sm.MODEL_FILE = out
    return out


def loo_atlas(name: str) -> Path:
    """The symphysis atlas without this mask's patient (as :func:`loo_shape_model`), made the one the
    repair loads (``symphysis_atlas.ATLAS_FILE``)."""
    from mandible_scaffold.repair import symphysis_atlas as sa

    patient = "nikolov_" + name.split("_", 1)[1].rstrip("ab")
    out = ROOT / "benchmarks" / "out" / "symphysis_atlas" / f"loo_{patient}.npz"
    sa.save_atlas(sa.load_atlas(sa.PACKAGED_FILE, exclude_patients=(patient,), mirrored=False), out)
    sa.ATLAS_FILE = out
    return out


def stump_steps(rep, intact, arch_, half: float, e_si) -> list[float]:
    """The lower border's step at each stump of a midline gap (cuts at +-``half`` mm of arch): its
    difference to the intact mandible 1 mm inside the gap minus 1 mm on the stump, mm (one per cut)."""
    steps = []
    for s0, into in ((-half, 1.0), (half, -1.0)):
        diff = [_lower_border(rep, *at(*arch_, s0 + o), e_si) - _lower_border(intact, *at(*arch_, s0 + o), e_si)
                for o in (-into, into)]
        steps.append(abs(diff[1] - diff[0]))
    return steps


def _seam_loop(mesh, p, n, onto, reach_mm: float = 25.0):
    """:func:`_body_loop` in the plane (p, n), projected into the parallel plane through ``onto``
    (m, 3); None when there is none."""
    lp = _body_loop(mesh, p, n, reach_mm)
    return None if lp is None else lp - np.outer((lp - onto) @ n, n)


def seam_steps(rep, intact, arch_, half: float, across_mm: float = 1.0) -> list[dict]:
    """The step of the surface where a midline fill meets each stump (issue 27's sense: the fill's end
    against the stump's face): the repair's cross-sections ``across_mm`` apart, centred on each cut
    (vertical cuts at +-``half`` mm of arch, normals along the arch), projected into the cut's plane;
    ``max_mm`` / ``mean_mm``: the largest and the mean distance of either loop to the other (symmetric),
    and ``intact_max_mm``: the same for the intact mandible at the same two planes (how much the bone
    itself changes over that distance). One dict per cut; NaNs where a section is missing."""
    out = []
    for s0 in (-half, half):
        p, t = at(*arch_, s0)
        row = {}
        for key, mesh in (("", rep), ("intact_", intact)):
            a = _seam_loop(mesh, p - 0.5 * across_mm * t, t, p)
            b = _seam_loop(mesh, p + 0.5 * across_mm * t, t, p)
            if a is None or b is None:
                row.update({key + "max_mm": float("nan"), key + "mean_mm": float("nan")})
                continue
            d = np.r_[loop_gaps(a, b), loop_gaps(b, a)]
            row.update({key + "max_mm": float(d.max()), key + "mean_mm": float(d.mean())})
        out.append(row)
    return out


def open_midline_case(name: str, length_mm: float = 45.0, png: str = "/tmp/repair_png") -> list[dict]:
    """The BoneReconstructionPlanner-like case of issue 27: a shared mask (``name``, e.g.
    oncologist_0522c0519) cut ``length_mm`` across the midline (vertical cuts at +-length/2 of arch),
    written as an open mesh as a planning tool exports it (repair.meshinput.open_sample_from_mask, no
    chip), imported (caps), and repaired by the loft and by the shape model without the patient.
    Rows: surface distances, the shape measures over the gap and 5 mm of each stump, and the lower
    border's step at each stump (its difference to the intact mask 1 mm inside the gap minus 1 mm on
    the stump, mm)."""
    from mandible_scaffold.config import load_case
    from mandible_scaffold.repair.meshinput import import_mesh, open_sample_from_mask

    mask = MASKS / f"validation_{name}.nrrd"
    intact = mask_mesh(str(mask))
    plane0 = find_symmetry_plane(intact)
    s_a, c_a, t_a = arch_centreline(intact, plane0)
    e_si = frame(plane0)[2]
    arch_ = (s_a, c_a, unit(t_a - (t_a @ e_si)[:, None] * e_si))
    half = length_mm / 2
    planes = midline_planes(arch_, half)
    ds = DefectSettings(planes=planes, side="midline")
    path = Path(png) / f"open_midline_{name}.stl"
    Path(png).mkdir(parents=True, exist_ok=True)
    open_sample_from_mask(mask, ds, chip_mm=0.0).export(path)
    inp = load_case(ROOT / "config" / "cases" / "mesh_0522c0014.yaml").input.model_copy(update={"path": path})
    original, _ = import_mesh(path, inp)
    loo_shape_model(name)
    loo_atlas(name)
    region = defect_region(intact, ds, plane0)
    rows = []
    for label, meth, fit in (("loft", "loft", "modes"), ("shape_model", "shape_model", "modes"),
                             ("shape_model_mean", "shape_model", "mean"), ("shape_model_atlas", "shape_model", "atlas")):
        rep, _, rpt = repair_model(original, ds, RepairSettings(hole_fill=HoleFillSettings(method=meth,
                                                                                          shape_model_fit=fit)))
        row = dict(case=name, defect=f"open midline {length_mm:g} mm", method=label, **surface_metrics(rep, intact, region),
                   **shape_measures(rep, intact, plane0, arch_, -half - 5.0, half + 5.0))
        row.update(stump_steps_mm=stump_steps(rep, intact, arch_, half, e_si),
                   seam_steps=seam_steps(rep, intact, arch_, half),
                   fit_seconds=(rpt.get("shape_model") or {}).get("seconds",
                                                                   (rpt.get("shape_model") or {}).get("atlas_seconds")))
        rows.append(row)
        render([original, rep, intact], ["open mesh, imported", f"repair ({label})", "intact"],
               Path(png) / f"open_midline_{name}_{label}.png", region=region.mesh)
        print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    return rows


def annotator_floor(widths) -> list[dict]:
    """The midline measures of the ground truth against itself: for every mask, the other annotator's
    mask of the same patient (both drew each CT independently) taken as the 'repair' over gaps of
    ``widths`` mm across the symphysis, placed as for the repairs, with the same measures (surface
    distances over the region, symphysis height, chin projection, lower border). What no repair can be
    measured to beat on these masks: the masks are ~1 x 1 x 2.5 mm, so a height is read on 2.5 mm slices,
    and the two annotators differ by a slice or two at the symphysis of some patients."""
    files = sorted(glob.glob(str(MASKS / "*.nrrd")))
    meshes = {Path(f).stem.replace("validation_", ""): mask_mesh(f) for f in files}
    rows = []
    for name, intact in meshes.items():
        ann, case = name.split("_", 1)
        other = meshes.get(("radiographer" if ann == "oncologist" else "oncologist") + "_" + case)
        if other is None:
            continue
        plane0 = find_symmetry_plane(intact)
        s_a, c_a, t_a = arch_centreline(intact, plane0)
        e_si = frame(plane0)[2]
        arch_ = (s_a, c_a, unit(t_a - (t_a @ e_si)[:, None] * e_si))
        for w in widths:
            half = w / 2
            planes = midline_planes(arch_, half)
            region = defect_region(intact, DefectSettings(planes=planes, side="midline"), plane0)
            row = dict(case=name, defect="midline", method="other annotator", width_mm=w,
                       **surface_metrics(other, intact, region),
                       **shape_measures(other, intact, plane0, arch_, -half - 5.0, half + 5.0),
                       stump_steps_mm=stump_steps(other, intact, arch_, half, e_si),
                       seam_steps=seam_steps(other, intact, arch_, half))
            rows.append(row)
            print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()
                   if k not in ("seam_steps", "stump_steps_mm")}, flush=True)
    return rows


def print_shape_table(rows, within_mm: float = 2.0):
    """Midline repairs by method: the shape measures of :func:`shape_measures` (medians of the
    absolute errors, and the share within ``within_mm``), beside the surface distances' target."""
    print("\n| midline method | n | errors | mean med | within 1.5 / 3.5 mm | symphysis height err med | "
          f"within {within_mm:g} mm | chin projection err med | within {within_mm:g} mm | lower border dev max med | "
          "lower border step med / max | stump step max med, <= 1 mm | seam step max med, <= 1 mm (intact med) | all four |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    mine = [r for r in rows if r["defect"] == "midline"]
    widths = sorted({r["width_mm"] for r in mine if r.get("width_mm") is not None})
    groups = [(m, w) for m in sorted({r.get("method", "") for r in mine}) for w in ([None] + widths if len(widths) > 1
                                                                                       else [None])]
    for meth, w in groups:
        sel = [r for r in mine if r.get("method", "") == meth and (w is None or r.get("width_mm") == w)]
        meth = meth if w is None else f"{meth} {w:g} mm"
        ok = [r for r in sel if "error" not in r and "symphysis_height_err_mm" in r]
        if not ok:
            continue
        h = np.abs([r["symphysis_height_err_mm"] for r in ok])
        c = np.abs([r["chin_projection_err_mm"] for r in ok])
        lb = np.array([r["lower_border_dev_max_mm"] for r in ok])
        st = np.array([r["lower_border_step_mm"] for r in ok])
        surf = np.array([r["mean_mm"] <= 1.5 and r["hd95_mm"] <= 3.5 for r in ok])
        allf = surf & (h <= within_mm) & (c <= within_mm)
        ss = np.array([max(r["stump_steps_mm"]) if r.get("stump_steps_mm") else np.nan for r in ok])
        sm = np.array([np.nanmax([c["max_mm"] for c in r["seam_steps"]]) if r.get("seam_steps") else np.nan for r in ok])
        si = np.array([np.nanmax([c["intact_max_mm"] for c in r["seam_steps"]]) if r.get("seam_steps") else np.nan
                       for r in ok])
        seam = (f"{np.nanmedian(sm):.2f}, {int(np.sum(sm <= 1.0))} / {len(ok)} ({np.nanmedian(si):.2f})"
                if np.isfinite(sm).any() else "-")
        print(f"| {meth} | {len(sel)} | {len(sel) - len(ok)} | {np.median([r['mean_mm'] for r in ok]):.2f} | "
              f"{100 * surf.mean():.0f} % | {np.nanmedian(h):.2f} | {100 * np.mean(h <= within_mm):.0f} % | "
              f"{np.nanmedian(c):.2f} | {100 * np.mean(c <= within_mm):.0f} % | {np.nanmedian(lb):.2f} | "
              f"{np.nanmedian(st):.2f} / {np.nanmax(st):.2f} | "
              f"{np.nanmedian(ss) if np.isfinite(ss).any() else float('nan'):.2f}, {int(np.sum(ss <= 1.0))} / {len(ok)} | "
              f"{seam} | {100 * allf.mean():.0f} % |")


def print_withheld(rows):
    """Per one-stump kind: the repair's plane against the intact mandible's plane with the same bone
    withheld (medians, and the rank correlation of the two placements)."""
    from scipy.stats import spearmanr

    print("\n| kind | n | plane dev deg (repair) | plane dev deg (withheld) | placement mm (repair) | "
          "placement mm (withheld) | Spearman r |")
    print("|---|---|---|---|---|---|---|")
    for kind in ONE_STUMP:
        sel = [r for r in rows if r["defect"] == kind and "placement_withheld_mm" in r]
        if len(sel) < 3:
            continue
        a = [r["placement_mm"] for r in sel]
        b = [r["placement_withheld_mm"] for r in sel]
        print(f"| {kind} | {len(sel)} | {np.median([r['plane_dev_deg'] for r in sel]):.2f} | "
              f"{np.median([r['plane_withheld_deg'] for r in sel]):.2f} | {np.median(a):.2f} | {np.median(b):.2f} | "
              f"{spearmanr(a, b)[0]:+.2f} |")


def _source_rows(plane: dict, plane0: dict) -> dict:
    """Each plane source's angle to the intact plane (``plane_<source>_deg``) and whether the sources
    disagreed (repair.plane_sources), from a repair's plane dict."""
    out = {f"plane_{src['source']}_deg": plane_angle_deg(src["normal"], plane0["normal"])
           for src in plane.get("sources") or []}
    # a given plane (repair.plane) carries its own agreement with the bone (a dict), not the sources' pairs
    if isinstance(plane.get("agreement"), list) and plane["agreement"]:
        out.update(sources_angle_deg=plane["agreement"][0]["angle_deg"],
                   sources_offset_mm=plane["agreement"][0]["offset_mm"], sources_disagree=bool(plane["disagrees"]))
    return out


def _condyle_to_intact(repair, intact, plane0, side: str) -> float:
    """Distance (mm) from the rebuilt condyle's centre to the intact mandible's on the defect side
    (:func:`repair.posture.condyle_centre`, both in the intact mandible's plane); NaN when either has
    none."""
    from mandible_scaffold.repair.posture import condyle_centre as head_centre

    a, b = head_centre(repair, plane0, side), head_centre(intact, plane0, side)
    return float(np.linalg.norm(a - b)) if a is not None and b is not None else float("nan")


def _condyle_floor(intact, plane0, side: str) -> float:
    """What a perfect mirror gives the condyle: the intact healthy condyle reflected across the intact
    plane against the intact condyle on the defect side (mm; the patient's asymmetry there)."""
    from mandible_scaffold.repair.posture import condyle_centre as head_centre

    other = "right" if side == "left" else "left"
    a, b = head_centre(intact, plane0, other), head_centre(intact, plane0, side)
    if a is None or b is None:
        return float("nan")
    M = np.asarray(plane0["transform"], float)
    return float(np.linalg.norm(M[:3, :3] @ a + M[:3, 3] - b))


#: One-stump floor criterion (issue 28): within max(target, plain reflection + this), mean and HD95 each
STUMP_FLOOR_SLACK_MM = 0.5
STUMP_CONDYLE_MM = 3.0


def stump_floor_rows(rows) -> list[dict]:
    """Every one-stump repair row paired with the plain reflection across the intact plane on the same
    cut (``floor/plain-reflection``, from ``--floor``): its excess mean and HD95 over that floor (mm),
    whether it is within max(target, floor + ``STUMP_FLOOR_SLACK_MM``) in both, and the rebuilt
    condyle's distance to the intact one (mm)."""
    floor = {(r["case"], r["defect"]): r for r in rows
             if r.get("method") == "floor/plain-reflection" and "error" not in r}
    out = []
    for r in rows:
        if r["defect"] not in ONE_STUMP or str(r.get("method", "")).startswith("floor/"):
            continue
        f = floor.get((r["case"], r["defect"]))
        if f is None:
            continue
        tm, th = TARGETS[r["defect"]]
        row = dict(case=r["case"], defect=r["defect"], method=r.get("method", "error"), floor_mean_mm=f["mean_mm"],
                   floor_hd95_mm=f["hd95_mm"], error="error" in r)
        if "error" not in r:
            row.update(mean_mm=r["mean_mm"], hd95_mm=r["hd95_mm"], excess_mean_mm=r["mean_mm"] - f["mean_mm"],
                       excess_hd95_mm=r["hd95_mm"] - f["hd95_mm"],
                       within_floor=bool(r["mean_mm"] <= max(tm, f["mean_mm"] + STUMP_FLOOR_SLACK_MM)
                                         and r["hd95_mm"] <= max(th, f["hd95_mm"] + STUMP_FLOOR_SLACK_MM)),
                       within_target=bool(r["mean_mm"] <= tm and r["hd95_mm"] <= th),
                       condyle_intact_mm=r.get("condyle_intact_mm", float("nan")),
                       condyle_floor_mm=r.get("condyle_floor_mm", float("nan")),
                       plane_dev_deg=r.get("plane_dev_deg", float("nan")))
        out.append(row)
    return out


def print_stump_table(rows):
    """Issue 28's one-stump table: per kind and method, the excess HD95 / mean over the plain reflection
    across the intact plane (median / max), the count within max(target, floor + 0.5 mm), the floor's
    own count within target, and the rebuilt condyle to the intact one (median / max, count within
    ``STUMP_CONDYLE_MM``; in brackets the floor's count: the healthy condyle reflected across the
    intact plane, :func:`_condyle_floor`). Errors count as off target."""
    paired = stump_floor_rows(rows)
    if not paired:
        print("\n(one-stump floor table: run with --floor)")
        return
    print("\n| kind | method | n | errors | plane dev deg med | excess HD95 med / max | excess mean med / max | "
          "within max(target, floor + 0.5) | within target (floor: plain reflection) | "
          f"condyle to intact med / max | condyle within {STUMP_CONDYLE_MM:g} mm (floor) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in ONE_STUMP:
        for meth in sorted({r["method"] for r in paired if r["defect"] == kind and not r["error"]}):
            sel = [r for r in paired if r["defect"] == kind and (r["method"] == meth or r["error"])]
            ok = [r for r in sel if not r["error"]]
            eh = np.array([r["excess_hd95_mm"] for r in ok])
            em = np.array([r["excess_mean_mm"] for r in ok])
            cd = np.array([r["condyle_intact_mm"] for r in ok], float)
            cf = np.array([r["condyle_floor_mm"] for r in sel], float)
            fl = sum(1 for r in sel if r["floor_mean_mm"] <= TARGETS[kind][0] and r["floor_hd95_mm"] <= TARGETS[kind][1])
            print(f"| {kind} | {meth} | {len(sel)} | {len(sel) - len(ok)} | "
                  f"{np.nanmedian([r['plane_dev_deg'] for r in ok]):.2f} | "
                  f"{np.median(eh):+.2f} / {np.max(eh):+.2f} | {np.median(em):+.2f} / {np.max(em):+.2f} | "
                  f"{sum(r['within_floor'] for r in ok)} of {len(sel)} | "
                  f"{sum(r['within_target'] for r in ok)} of {len(sel)} ({fl}) | "
                  f"{np.nanmedian(cd):.2f} / {np.nanmax(cd):.2f} | {int(np.sum(cd <= STUMP_CONDYLE_MM))} of {len(sel)} "
                  f"({int(np.sum(cf <= STUMP_CONDYLE_MM))}) |")


TARGETS = {"lateral": (1.0, 2.5), "angle": (1.0, 2.5), "half": (1.0, 2.5), "ramus": (1.0, 2.5),
           "midline": (1.5, 3.5)}
EXPECTED_METHOD = {"lateral": "mirror", "angle": "mirror", "half": "mirror", "ramus": "mirror",
                   "midline": "hole_fill"}


def print_kind_table(rows, kinds):
    """Per kind: median and 90th percentile of mean distance and HD95, share within target, branch
    choice, correlation of the confidences with the error; one-stump: condyle and seam step."""
    from scipy.stats import spearmanr

    print("\n| kind | method | n | errors | mean med | mean P90 | HD95 med | HD95 P90 | within target | "
          "branch right | r(stump misfit, mean) | r(plane confidence, mean) | r(plane spread, mean) | "
          "r(predicted error, mean) | AUC(predicted error, off target) | condyle vs plain med/max | "
          "condyle vs truth-plane med | condyle to intact head med | seam step med/max | seam step <= 1 mm | "
          "seam jump (1 mm) med/max |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in kinds:
        mine = [r for r in rows if r["defect"] == kind]
        for meth in sorted({r.get("method", "") for r in mine}):
            sel = [r for r in mine if r.get("method", "") == meth]
            ok = [r for r in sel if "error" not in r]
            nerr = len(sel) - len(ok)
            if not ok:
                print(f"| {kind} | {meth} | {len(sel)} | {nerr} | | | | | 0 % | | | | | | | |")
                continue
            mean = np.array([r["mean_mm"] for r in ok])
            hd = np.array([r["hd95_mm"] for r in ok])
            tm, th = TARGETS[kind]
            within = sum(1 for r in ok if r["mean_mm"] <= tm and r["hd95_mm"] <= th) / len(sel)
            branch = sum(1 for r in ok if r["method"].split("/")[0] == EXPECTED_METHOD[kind]) / len(ok)
            branch_txt = "n/a" if meth.startswith("floor/") else f"{100 * branch:.0f} %"

            def corr(key):
                x = np.array([r.get(key) if r.get(key) is not None else np.nan for r in ok], float)
                good = np.isfinite(x)
                return f"{spearmanr(x[good], mean[good])[0]:+.2f}" if good.sum() >= 4 else "n/a"
            def auc(key):
                x = np.array([r.get(key) if r.get(key) is not None else np.nan for r in ok], float)
                off = np.array([not (r["mean_mm"] <= tm and r["hd95_mm"] <= th) for r in ok])
                good = np.isfinite(x)
                a, b = x[good & off], x[good & ~off]
                if not len(a) or not len(b):
                    return "n/a"
                # Mann-Whitney: chance that an off-target case has the higher predicted error
                return f"{np.mean([(ai > bi) + 0.5 * (ai == bi) for ai in a for bi in b]):.2f}"
            cond = one = head = step = ""
            if kind in ONE_STUMP and not meth.startswith("floor/"):
                cv = np.array([r.get("condyle_plain_mm", np.nan) for r in ok])
                ct = np.array([r.get("condyle_err_mm", np.nan) for r in ok])
                st = np.array([r.get("seam_step_mm", np.nan) for r in ok])
                cond = f"{np.nanmedian(cv):.2f} / {np.nanmax(cv):.2f}"
                one = f"{np.nanmedian(ct):.2f}"
                head = f"{np.nanmedian([r.get('condyle_truth_mm', np.nan) for r in ok]):.2f}"
                step = f"{np.nanmedian(st):.2f} / {np.nanmax(st):.2f} | {100 * np.mean(st[np.isfinite(st)] <= 1.0):.0f} %"
                sj = np.array([r.get("seam_jump_mm", np.nan) for r in ok], float)
                step += f" | {np.nanmedian(sj):.2f} / {np.nanmax(sj):.2f}" if np.isfinite(sj).any() else " | "
            else:
                step = " |  | "
            print(f"| {kind} | {meth} | {len(sel)} | {nerr} | {np.median(mean):.2f} | {np.percentile(mean, 90):.2f} | "
                  f"{np.median(hd):.2f} | {np.percentile(hd, 90):.2f} | {100 * within:.0f} % | {branch_txt} | "
                  f"{corr('stump_misfit_mm')} | {corr('confidence')} | {corr('plane_spread_mm')} | "
                  f"{corr('predicted_error_mm')} | {auc('predicted_error_mm')} | {cond} | {one} | {head} | {step} |")


if __name__ == "__main__":
    sys.exit(main())
