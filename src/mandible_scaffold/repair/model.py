"""Repair model (paper §3.2): mirror substitution and hole filling across the midline.

``repair_model(original, defect_settings, repair_settings) -> (repair, mirror, report)``

1. Defect region from the resection planes (:func:`defect.defect_region`).
2. Mid-sagittal plane, automatic (:func:`symmetry.find_symmetry_plane`, defect ignored) or given.
3. Mirror model: the original mapped by the registered reflection, refined by a rigid fit on
   the healthy bone next to the defect.
4. Position 1 or 2 (one side): repair = (original − region) ∪ (mirror ∩ region), seams smoothed.
   Position 3 (across the midline): the mirror substitutes what it covers (where the mirrored
   bone comes from healthy bone), the rest of the gap is bridged by a loft of the stump
   cross-sections along a C1 Hermite curve of the arch, tangent-continuous with the stumps
   (or, optionally, a screened Poisson surface on stump and loft points).
Every Boolean is manifold3d on inputs validated with ``is_volume`` and ``status()``; the result
is one watertight shell.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mandible_scaffold import tolerances as tol
from mandible_scaffold.repair.defect import (DefectRegion, _plane_basis, _point_loop_distance, build_region, check_manifold,
                     classify_position, loft_mesh, loop_gaps, mirror_margin, pick_loop, section_loops, stump_section,
                     sweep_sections, to_manifold, to_trimesh, unit)
from mandible_scaffold.errors import ConfigError, InputError, QAError, ScaffoldError
from mandible_scaffold.meshqa import self_intersecting_faces, shells
from mandible_scaffold.repair.symmetry import find_symmetry_plane, jackknife_spread, plane_agreement, plane_dict, trimmed_icp


# --------------------------------------------------------------------------- synthetic test shape


def synthetic_mandible(scale: float = 1.0, n_along: int = 120, n_around: int = 40) -> trimesh.Trimesh:
    """A mandible-like closed mesh, exactly symmetric about x = 0 (LPS mm, chin at -y).

    An elliptical tube swept along a parabolic arch that bends up into two rami; for tests
    and benchmarks (not anatomy).
    """
    import manifold3d as m3
    from scipy.interpolate import splev, splprep

    ctrl = np.array([[-4, -46, 0], [0, -46, 0], [14, -42, 0], [28, -30, 0], [38, -14, 0],
                     [44, 0, 2], [47, 12, 10], [48, 18, 26], [47, 17, 44], [46, 15, 56]], float) * scale
    tck, _ = splprep(ctrl.T, s=0, k=3)
    t = np.linspace(0, 1, n_along)
    curve = np.array(splev(t, tck)).T
    der = unit(np.array(splev(t, tck, der=1)).T)
    from mandible_scaffold.repair.defect import rotation_minimizing_frames
    u, w = rotation_minimizing_frames(curve, der, np.array([0, 0, 1.0]))
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))]
    fr = arc / arc[-1]
    a = (11.0 - 3.0 * np.exp(-((fr - 0.55) / 0.12) ** 2)) * scale   # height, narrower at the angle
    b = (6.0 - 1.5 * fr) * scale                                        # thickness
    th = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    rings = curve[:, None, :] + (a[:, None, None] * np.cos(th)[None, :, None] * u[:, None, :]
                                 + b[:, None, None] * np.sin(th)[None, :, None] * w[:, None, :])
    from mandible_scaffold.repair.defect import Sweep
    half = loft_mesh(Sweep(rings, curve, t))
    hm = to_manifold(half, "synthetic half")
    full = hm + hm.mirror([1.0, 0.0, 0.0])
    return to_trimesh(check_manifold(full, "synthetic mandible"))


# --------------------------------------------------------------------------- helpers


def transform_mesh(mesh: trimesh.Trimesh, M) -> trimesh.Trimesh:
    out = mesh.copy()
    out.apply_transform(np.asarray(M, float))   # trimesh re-orients faces for reflections
    return out


def _manifold_transform(man, M):
    M = np.asarray(M, float)
    return man.transform(M[:3, :4].tolist())


def _largest_shell(man, what: str, substitute_volume: float, setting: str):
    comps = sorted(shells(man), key=lambda c: -c.volume())
    if not comps:
        raise QAError(f"{what}: the result is empty")
    total = sum(c.volume() for c in comps)
    lost = total - comps[0].volume()
    if substitute_volume > 0 and lost > 0.05 * substitute_volume + 1.0:
        raise QAError(f"{what}: the substitute does not connect to the stumps ({lost:.0f} mm³ of "
                      f"{total:.0f} mm³ form separate pieces); check the defect planes and {setting}")
    return comps[0], float(lost), len(comps)


def smooth_seams(mesh: trimesh.Trimesh, seams, width: float, iterations: int) -> tuple[trimesh.Trimesh, int]:
    """Taubin smoothing restricted to vertices within ``width`` mm of the seam planes.

    ``seams``: list of (point, normal, centre, radius); a vertex is a seam vertex when it is
    within ``width`` of the plane and within 2 * radius + width of the centre.
    """
    if iterations == 0 or width == 0 or not seams:
        return mesh, 0
    v = mesh.vertices
    mask = np.zeros(len(v), bool)
    for p, n, c, r in seams:
        mask |= (np.abs((v - p) @ n) < width) & (np.linalg.norm(v - c, axis=1) < 2 * r + width)
    if not mask.any():
        return mesh, 0
    import scipy.sparse as sp

    out = mesh.copy()
    e = out.edges_unique
    nv = len(v)
    adj = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                        shape=(nv, nv)).tocsr()
    deg = np.asarray(adj.sum(axis=1)).ravel()
    L = sp.diags(1.0 / np.maximum(deg, 1)) @ adj          # umbrella operator
    keep = sp.diags((~mask).astype(float))
    L = (sp.diags(mask.astype(float)) @ L + keep).tocsr()   # pinned rows: identity
    trimesh.smoothing.filter_taubin(out, lamb=0.5, nu=0.53, iterations=iterations, laplacian_operator=L)
    # The union leaves slivers where substitute and stump meet, and smoothing turns some of them
    # over: on real masks the repair then crossed itself at 9-100 faces. So the smoothing is
    # unfolded, then undone around faces that still cross (turned over, or crossing without
    # turning). A vertex put back can meet another within float32 resolution, which the STL welds
    # into a non-manifold edge: of the three (undone, unfolded, plain smoothing) the STL holds as a
    # closed volume, the one that crosses itself least is kept (unfolding alone can cross more than
    # the plain smoothing: the phantom_midline sample, 62 faces against 32).
    from mandible_scaffold.meshqa import snap_to_stl_precision

    v0 = np.asarray(v, float)
    f = np.asarray(mesh.faces)
    n0 = _face_normals(v0, f)
    smoothed = np.asarray(out.vertices, float) - v0
    unfolded, _ = unfold(v0, f, smoothed)
    disp = unfolded.copy()
    adj = adj.tocsr()
    for _ in range(tol.REPAIR_SEAM_UNCROSS_ROUNDS):
        bad = np.einsum("ij,ij->i", n0, _face_normals(v0 + disp, f)) <= 0
        bad |= self_intersecting_faces(v0 + disp, f) & mask[f].any(axis=1)
        if not bad.any():
            break
        ring = np.zeros(nv)
        ring[np.unique(f[bad])] = 1.0
        disp[(adj @ ring + ring) > 0] = 0.0
    best = None
    for d in (disp, unfolded, smoothed):
        out.vertices = v0 + d
        if not snap_to_stl_precision(out).is_volume:
            continue
        crossing = int(self_intersecting_faces(out.vertices, f).sum())
        if best is None or crossing < best[0]:
            best = (crossing, d)
        if crossing == 0:
            break
    out.vertices = v0 + (best[1] if best is not None else smoothed)
    return out, int(mask.sum())


def local_register(mirror, original, region: DefectRegion, radius: float, settings):
    """Rigid refinement of the mirror on the healthy bone within ``radius`` mm of the region."""
    s = settings.symmetry
    tp, fi = trimesh.sample.sample_surface(original, 4 * s.n_samples, seed=s.seed)
    tn = original.face_normals[fi]
    sp, _ = trimesh.sample.sample_surface(mirror, s.n_samples, seed=s.seed + 1)
    near_t = region.contains(tp, margin=radius) & ~region.contains(tp, margin=s.exclude_margin_mm)
    near_s = region.contains(sp, margin=radius) & ~region.contains(sp, margin=s.exclude_margin_mm)
    if near_t.sum() < 200 or near_s.sum() < 200:
        return np.eye(4), {"local_registration": "skipped (too little healthy bone near the defect)"}
    tree = cKDTree(tp[near_t])
    trim = tol.REPAIR_LOCAL_TRIM_FRACTION
    _, r0 = trimmed_icp(sp[near_s], tree, tp[near_t], tn[near_t], trim=trim, iters=0)
    T, r1 = trimmed_icp(sp[near_s], tree, tp[near_t], tn[near_t], trim=trim, iters=s.max_iterations)
    k = int(trim * len(r0))
    rms0 = float(np.sqrt(np.mean(np.sort(r0)[:k] ** 2)))
    rms1 = float(np.sqrt(np.mean(np.sort(r1)[:k] ** 2)))
    if rms1 > rms0:
        return np.eye(4), {"local_rms_before_mm": rms0, "local_rms_after_mm": rms0, "local_registration": "kept global"}
    return T, {"local_rms_before_mm": rms0, "local_rms_after_mm": rms1, "local_registration": "applied",
               "local_points": int(near_s.sum())}


def _stump_fit(mirror, original, section, settings, radius: float):
    """Rigid trimmed ICP of the mirror onto one stump: the bone within ``radius`` mm of the cut, on
    the stump's side of it. Returns (T 4x4, info) or (None, info) when too little bone is there."""
    s = settings.symmetry
    p, n = section.point, section.normal
    tp, fi = trimesh.sample.sample_surface(original, 4 * s.n_samples, seed=s.seed + 7)
    tn = original.face_normals[fi]
    sp, _ = trimesh.sample.sample_surface(mirror, 2 * s.n_samples, seed=s.seed + 8)

    def near(x):
        along = (x - p) @ n                    # negative on the stump side
        # within the stump's own cross-section, grown: not the ramus rising behind an angle cut
        across = np.linalg.norm(_across(x - section.centroid, n), axis=1)
        return (along < -s.exclude_margin_mm) & (along > -radius) & (across < tol.REPAIR_WARP_ACROSS * section.radius)

    nt, ns = near(tp), near(sp)
    if nt.sum() < 150 or ns.sum() < 150:
        return None, {"points": int(ns.sum()), "fit": "skipped (too little stump bone near the cut)"}
    tree = cKDTree(tp[nt])
    trim = tol.REPAIR_LOCAL_TRIM_FRACTION
    _, r0 = trimmed_icp(sp[ns], tree, tp[nt], tn[nt], trim=trim, iters=0)
    T, r1 = trimmed_icp(sp[ns], tree, tp[nt], tn[nt], trim=trim, iters=s.max_iterations)
    k = int(trim * len(r0))
    rms0, rms1 = (float(np.sqrt(np.mean(np.sort(r)[:k] ** 2))) for r in (r0, r1))
    if rms1 > rms0:
        T = np.eye(4)
    shift = _across((T[:3, :3] @ section.centroid + T[:3, 3] - section.centroid)[None], section.normal)[0]
    return T, {"points": int(ns.sum()), "rms_before_mm": rms0, "rms_after_mm": min(rms0, rms1),
               "shift_at_cut_mm": float(np.linalg.norm(shift))}


def _across(d, axis):
    """Displacements ``d`` (n, 3) without their component along ``axis`` (the arch at a cut): a
    stump is a tube there, so a fit on it cannot tell a slide along the arch from a true offset."""
    axis = unit(axis)
    return d - np.outer(d @ axis, axis)


def warp_to_stumps(mirror, original, region: DefectRegion, settings):
    """Bend the mirror model so it meets every stump: a smooth displacement field (LPS mm).

    Each stump gets a rigid fit of the mirror onto the bone next to its cut (:func:`_stump_fit`);
    the field equals that fit's displacement at the cut, across the arch (along it a tube-like stump
    does not fix the fit). Two stumps: a thin-plate spline
    (``scipy.interpolate.RBFInterpolator``) through the displacements sampled in a band around
    both cuts, so the mirrored segment is bent, not turned, from one stump to the other. One
    stump: the displacement fades out (C1 smoothstep) over ``repair.warp_blend_mm`` beyond the
    cut, so the far end (condyle in its joint) stays where the plain reflection puts it.

    Returns (warped mirror, info); the mirror unchanged when no stump can be fitted or the
    field would fold the surface.
    """
    from scipy.interpolate import RBFInterpolator

    fits, infos = [], []
    for sec in region.sections:
        T, info = _stump_fit(mirror, original, sec, settings, settings.warp_fit_mm)
        fits.append(T)
        infos.append(info)
    out = {"stumps": infos}
    if all(T is None for T in fits):
        out["warp"] = "not applied (no stump bone to fit)"
        return mirror, out
    v = np.asarray(mirror.vertices, float)
    if len(region.sections) == 1:
        sec = region.sections[0]
        T = np.eye(4) if fits[0] is None else fits[0]
        along = (v - sec.point) @ sec.normal
        inside = region.contains(v, margin=settings.warp_fit_mm)
        # The fade must end well before the far end of the substitute (the condyle in its joint):
        # a short ramus stump leaves only ~40 mm to the condyle.
        reach = float(along[inside].max()) if inside.any() else settings.warp_blend_mm
        blend = max(tol.REPAIR_SECTION_MORPH_MIN_BLEND_MM,
                    min(settings.warp_blend_mm, tol.REPAIR_SECTION_MORPH_REACH_SHARE * reach))
        h = np.clip(along / blend, 0, 1)
        w = _fade(h) * inside
        disp = w[:, None] * _across(v @ T[:3, :3].T + T[:3, 3] - v, sec.normal)
        # A rigid fit cannot follow a local difference of the two sides at the cut (a notch of the
        # lower border on one side only): the residual between the stump's cross-section and the
        # mirror's there is carried over, fading out the same way, so the seam has no step.
        morph, minfo = _section_morph(v + disp, mirror.faces, sec)
        out["section_morph"] = minfo
        if morph is not None:
            disp = disp + w[:, None] * morph
        out["blend_mm"] = blend
    else:
        ctrl, vals = [], []
        rng = np.random.default_rng(settings.symmetry.seed)
        for sec, T in zip(region.sections, fits):
            T = np.eye(4) if T is None else T
            band = (np.abs((v - sec.point) @ sec.normal) < settings.warp_band_mm) & \
                (np.linalg.norm(v - sec.centroid, axis=1) < 2.5 * sec.radius)
            idx = np.flatnonzero(band)
            if len(idx) > 300:
                idx = rng.choice(idx, 300, replace=False)
            ctrl.append(v[idx])
            vals.append(_across(v[idx] @ T[:3, :3].T + T[:3, 3] - v[idx], sec.normal))
        ctrl, vals = np.vstack(ctrl), np.vstack(vals)
        if len(ctrl) < 20:
            out["warp"] = "not applied (no mirror bone at the cuts)"
            return mirror, out
        rbf = RBFInterpolator(ctrl, vals, kernel="thin_plate_spline", smoothing=settings.warp_smoothing)
        near = region.contains(v, margin=settings.warp_fit_mm)
        disp = np.zeros_like(v)
        disp[near] = rbf(v[near])
        out["control_points"] = int(len(ctrl))
    disp, out["folds"] = unfold(v, mirror.faces, disp)
    warped = mirror.copy()
    warped.vertices = v + disp
    mag = np.linalg.norm(disp, axis=1)
    out.update(max_displacement_mm=float(mag.max()), mean_displacement_in_region_mm=float(
        mag[region.contains(v)].mean()) if region.contains(v).any() else 0.0)
    if not warped.is_volume or warped.volume <= 0:
        out["warp"] = "not applied (the field would fold the surface)"
        return mirror, out
    out["warp"] = "thin-plate spline between the stumps" if len(region.sections) == 2 else \
        f"stump fit and section morph faded out over {out['blend_mm']:.0f} mm beyond the cut"
    return warped, out


def _face_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    t = v[faces]
    return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])


def unfold(v: np.ndarray, faces: np.ndarray, disp: np.ndarray,
           iterations: int = tol.REPAIR_UNFOLD_ITERATIONS) -> tuple[np.ndarray, dict]:
    """A displacement field (n, 3, mm) with its folds smoothed out.

    A field that varies faster than the bone is thick (a thin alveolar crest whose two walls are
    matched to different parts of the stump's section) turns faces over, and the displaced surface
    crosses itself: valid for ``is_volume``, but a Boolean on it and the printed part carry the
    fold. Where a face turns over (its normal against the undisplaced one), the field at its
    vertices and their neighbours is replaced by its neighbourhood mean (one Laplacian pass),
    until no face turns over or ``iterations`` passes are spent; elsewhere it is kept as it is.

    Returns (disp, info): ``info`` counts the faces turned over before and after.
    """
    from trimesh.smoothing import laplacian_calculation

    disp = np.array(disp, float)
    n0 = _face_normals(v, faces)

    def flipped(d, fi=slice(None)):
        return np.einsum("ij,ij->i", n0[fi], _face_normals(v + d, faces[fi])) <= 0

    bad = flipped(disp)
    before = int(bad.sum())
    if before == 0:
        return disp, {"turned_over_before": 0, "turned_over_after": 0, "passes": 0}
    L = laplacian_calculation(trimesh.Trimesh(v, faces, process=False)).tocsr()
    A = (L != 0).astype(float)
    passes = 0
    while bad.any() and passes < iterations:
        sel = np.zeros(len(v))
        sel[np.unique(faces[bad])] = 1.0
        grow = (A @ sel + sel) > 0
        disp[grow] = (L @ disp)[grow]
        # only faces with a vertex that moved can change: the whole mesh's normals every pass
        # took 8 of the sample repair's 31 s
        touched = np.flatnonzero(grow[faces].any(axis=1))
        bad[touched] = flipped(disp, touched)
        passes += 1
    return disp, {"turned_over_before": before, "turned_over_after": int(bad.sum()), "passes": passes}


def _fade(h: np.ndarray) -> np.ndarray:
    """1 at the cut (h = 0) to 0 at h = 1, smoothstep: no kink at either end of the fade."""
    return 1 - (3 * h ** 2 - 2 * h ** 3)


def _morph_warnings(warp: dict) -> list[dict]:
    """A warning when a cut's section morph was refused: the seam there is closed by the rigid
    stump fit alone and can show a step. Where the placed mirror fits the stump's bone beside that
    cut closely (``warp["stumps"][k]["rms_before_mm"]`` within ``tol.REPAIR_STUMP_MATCH_MM``) the
    plane is not the cause: the sections differ in one part only (on the sample phantom, a tooth the
    healthy side has at the cut and the stump lost with the segment), and the message says so."""
    from mandible_scaffold.checks import warning

    sm = warp.get("section_morph") if isinstance(warp, dict) else None
    if not isinstance(sm, dict):
        return []
    per_cut = sm.get("sections", [sm])
    stumps = warp.get("stumps") or []
    why, matched = [], []
    for k, i in enumerate(per_cut):
        if isinstance(i, dict) and not i.get("applied") and i.get("why"):
            why.append(f"cut {k + 1}: {i['why']}")
            fit = stumps[k] if k < len(stumps) and isinstance(stumps[k], dict) else {}
            rms = fit.get("rms_before_mm")
            if rms is not None and rms <= tol.REPAIR_STUMP_MATCH_MM:
                matched.append(f"cut {k + 1}: {rms:.2f} mm RMS")
    if "sections" in sm and not sm.get("applied") and sm.get("why"):
        why.append(sm["why"])
    if not why:
        return []
    if matched and len(matched) == len(why):
        advice = (f"the mirror fits the stump's bone beside the cut closely ({'; '.join(matched)}), so the plane is "
                  "not the cause: the two sides differ in one part of the section only (a tooth at the cut on one "
                  "side, e.g. one taken out with the segment: teeth are removed from the prosthesis; or bone one "
                  "side lacks); look at the repair at the cut")
    else:
        advice = ("look at the repair at the cut, and if the mirrored bone sits visibly off the stump give "
                  "repair.plane (the automatic plane is the usual cause)")
    return [warning("repair_seam_not_morphed",
                    f"the mirror's cross-section was not morphed onto the stump's ({'; '.join(why)}): the seam may "
                    f"show a step there; {advice}", serious=False)]


def _oriented_loop(loop, normal, n: int) -> np.ndarray:
    """``loop`` resampled to ``n`` points by arc length, counter-clockwise about ``normal``."""
    from mandible_scaffold.repair.defect import resample_loop

    r = resample_loop(loop, n)
    u, w = _plane_basis(normal)
    x, y = r @ u, r @ w
    if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:
        r = r[::-1]
    return r


def _section_morph(v, faces, section):
    """Per-vertex displacement (n, 3) that takes the mirror's cross-section at a cut onto the stump's.

    ``v``, ``faces``: the placed mirror. The two sections are matched by arc length; a vertex gets
    the inverse-distance mean of the displacements of the nearest matched points of the mirror's
    section, measured in the cut plane. Returns (None, info) when the mirror has no section there or the match is
    implausible (then the rigid stump fit alone closes the seam).
    """
    from mandible_scaffold.repair.defect import loop_area, pick_loop, section_loops

    n_pts = tol.REPAIR_SECTION_MORPH_POINTS
    p, nrm = section.point, section.normal
    off = tol.DEFECT_SECTION_OFFSET_MM
    loops = section_loops(trimesh.Trimesh(v, faces, process=False), p - off * nrm, nrm)
    mloop = pick_loop(loops, section.centroid - off * nrm, nrm, 2 * section.radius) if loops else None
    if mloop is None:
        return None, {"applied": False, "why": "the mirror has no cross-section at the cut"}
    area_m, area_s = loop_area(mloop, nrm), loop_area(section.loop, nrm)
    if area_m < tol.REPAIR_SECTION_MORPH_MIN_AREA_SHARE * area_s:
        return None, {"applied": False, "why": f"the mirror's cross-section at the cut encloses {area_m:.0f} mm² against "
                      f"the stump's {area_s:.0f} mm² (under {tol.REPAIR_SECTION_MORPH_MIN_AREA_SHARE:g} x): a sliver "
                      "of bone, not the same bone"}
    # points matched by arc length (the cyclic shift that best aligns the two shapes), each
    # displacement then kept only across the mirror's section (normal to it, in the cut plane):
    # matched by arc length alone they also slide along the surface and move a rounded lower
    # border; matched to the nearest point they miss a notch deeper than the sections are apart
    a = _oriented_loop(section.loop, nrm, n_pts)
    b = _oriented_loop(mloop + off * nrm, nrm, n_pts)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    costs = [np.sum((a - ca - np.roll(b, -k, axis=0) + cb) ** 2) for k in range(n_pts)]
    b = np.roll(b, -int(np.argmin(costs)), axis=0)
    across = unit(np.cross(np.roll(b, -1, axis=0) - np.roll(b, 1, axis=0), nrm))
    d = np.einsum("ij,ij->i", a - b, across)[:, None] * across
    d -= np.outer(d @ nrm, nrm)
    mag = np.linalg.norm(d, axis=1)
    info = {"applied": True, "max_mm": float(mag.max()), "mean_mm": float(mag.mean()),
            "centroid_shift_mm": float(np.linalg.norm(_across((ca - cb)[None], nrm)[0]))}
    limit = tol.REPAIR_SECTION_MORPH_MAX_SHARE * section.radius
    if mag.max() > limit:
        # Matched by arc length, a part one section has and the other lacks (an alveolus with teeth
        # against a toothless one) shifts every match around the loop. Matched along the mirror
        # section's normals instead, the parts both have (the lower border) still meet.
        d2, matched = _normal_match(a, b, across, nrm, limit)
        share = float(matched.mean())
        why = (f"the sections differ by up to {mag.max():.1f} mm (more than {tol.REPAIR_SECTION_MORPH_MAX_SHARE:g} x "
               "the stump's radius)")
        if share < tol.REPAIR_SECTION_NORMAL_MATCH_MIN_SHARE:
            info.update(applied=False, why=f"{why}, and only {100 * share:.0f} % of the mirror's section lies within "
                        f"{limit:.1f} mm of the stump's along its normals: too different to morph one onto the other")
            return None, info
        # Only a part the mirror lacks is left to its neighbours. A part it has and the stump lacks
        # (a tooth the healthy side keeps at the cut) is bone the substitute may rightly carry: the
        # morph would squash it onto the stump's crest, so the rigid stump fit alone closes the seam.
        from matplotlib.path import Path as MPath

        u, w = _plane_basis(nrm)
        gap = np.array([_point_loop_distance(a, q) for q in b])
        outside = ~MPath(np.c_[a @ u, a @ w]).contains_points(np.c_[b @ u, b @ w]) & (gap > limit)
        if np.any(outside):
            info.update(applied=False, why=f"{why}: the mirror's section has a part the stump's lacks "
                        f"({100 * float(np.mean(outside)):.0f} % of it lies over {limit:.1f} mm outside "
                        "the stump's section)")
            return None, info
        d = d2
        mag = np.linalg.norm(d, axis=1)
        info.update(match="along the normals", arc_length_max_mm=info["max_mm"], matched_share=share,
                    max_mm=float(mag.max()), mean_mm=float(mag.mean()),
                    note=f"{why} by arc length: matched along the mirror section's normals instead, "
                         f"{100 * share:.0f} % of it within {limit:.1f} mm of the stump's; the rest follows its "
                         "neighbours (a part of the section one side lacks is not rebuilt)")
    # in-plane distances: a vertex beyond the cut takes the displacement of the section it continues
    vp = v - np.outer((v - p) @ nrm, nrm)
    dist, idx = cKDTree(b).query(vp, k=tol.REPAIR_SECTION_MORPH_NEIGHBOURS)
    wts = 1.0 / np.maximum(dist, 0.25) ** 2
    disp = np.einsum("ik,ikj->ij", wts, d[idx]) / wts.sum(axis=1, keepdims=True)
    return disp, info


def _normal_match(a: np.ndarray, b: np.ndarray, normals: np.ndarray, plane_normal, limit: float):
    """Displacements (n, 3) that take each point of loop ``b`` along its in-plane normal
    (``normals``, (n, 3) unit) to the nearest crossing with loop ``a`` (both (n, 3) LPS mm, in the
    plane of normal ``plane_normal``), and which points found one within
    ``limit`` mm. The others take the displacement of their matched neighbours along the loop
    (linear, cyclic), so the loop moves as one piece.
    """
    seg0, seg1 = a, np.roll(a, -1, axis=0)
    e = seg1 - seg0                                            # (m, 3) stump segments
    # b_i + t n_i = seg0_j + s e_j, solved in the plane by 2-D cross products
    u, w = _plane_basis(plane_normal)
    n2 = np.stack([normals @ u, normals @ w], axis=1)          # (n, 2)
    e2 = np.stack([e @ u, e @ w], axis=1)                      # (m, 2)
    r2 = np.stack([(seg0[None] - b[:, None]) @ u, (seg0[None] - b[:, None]) @ w], axis=2)   # (n, m, 2)

    def cross(x, y):
        return x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]

    den = cross(n2[:, None, :], e2[None, :, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(r2, e2[None]) / den
        s = cross(r2, n2[:, None, :]) / den
    t = np.where((np.abs(den) > 1e-9) & (s >= 0) & (s <= 1), t, np.inf)
    k = np.argmin(np.abs(t), axis=1)
    tb = t[np.arange(len(b)), k]
    ok = np.abs(tb) <= limit
    d = np.zeros_like(b)
    if ok.any():
        d[ok] = tb[ok, None] * normals[ok]
        idx = np.arange(len(b))
        for c in range(3):
            d[~ok, c] = np.interp(idx[~ok], idx[ok], d[ok, c], period=len(b))
        # normals fan out at a corner of the section (the lower border's edge): neighbours would
        # move apart or cross, so the field is smoothed along the loop (Gaussian, cyclic)
        step = float(np.mean(np.linalg.norm(np.roll(b, -1, axis=0) - b, axis=1)))
        sigma = tol.REPAIR_SECTION_NORMAL_MATCH_SMOOTH_MM / max(step, 1e-6)
        half = int(np.ceil(3 * sigma))
        if half > 0:
            k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
            k /= k.sum()
            # wrap padding repeats the loop when the kernel is longer than it (a small section
            # sampled finely): a plain slice of its ends would then give fewer points than it has
            d = np.stack([np.convolve(np.pad(d[:, c], half, mode="wrap"), k, mode="valid")
                          for c in range(3)], axis=1)
    return d, ok


def _morph_at_both_cuts(mirror, region: DefectRegion, rs):
    """Two stumps, after the rigid re-fit on both: each cut's section morph (:func:`_section_morph`),
    fading out over half the way to the other cut, so both seams close and the middle of the
    segment stays where the re-fit put it."""
    v = np.asarray(mirror.vertices, float)
    secs = region.sections
    gap = float(np.linalg.norm(secs[0].centroid - secs[1].centroid))
    blend = min(rs.warp_blend_mm, tol.REPAIR_SECTION_MORPH_REACH_SHARE * gap)
    inside = region.contains(v, margin=rs.warp_fit_mm)
    disp = np.zeros_like(v)
    infos = []
    for sec in secs:
        morph, info = _section_morph(v, mirror.faces, sec)
        infos.append(info)
        if morph is None:
            continue
        h = np.clip(((v - sec.point) @ sec.normal) / blend, 0, 1)
        disp += (_fade(h) * inside)[:, None] * morph
    if not any(i.get("applied") for i in infos):
        return mirror, {"sections": infos, "applied": False}
    disp, folds = unfold(v, mirror.faces, disp)
    out = mirror.copy()
    out.vertices = v + disp
    if not out.is_volume or out.volume <= 0:
        return mirror, {"sections": infos, "applied": False, "why": "the morph would fold the surface"}
    return out, {"sections": infos, "applied": True, "blend_mm": blend, "folds": folds}


def section_difference(warp: dict) -> float | None:
    """Mean over the cuts of how far the mirror's cross-section had to move to meet the stump's
    (:func:`_section_morph`, mean displacement, mm; also when the morph was refused; for a gap
    across the midline or with ``repair.fit: none`` the comparison without a morph), or None when
    no section was compared (``repair.fit: warp``, or the mirror has no section at the cuts)."""
    if not isinstance(warp, dict):
        return None
    sm = warp.get("section_morph")
    if isinstance(sm, dict):
        cuts = sm.get("sections", [sm])
    elif isinstance(warp.get("section_compare"), list):
        cuts = warp["section_compare"]
    else:
        return None
    cuts = [c for c in cuts if isinstance(c, dict) and c.get("mean_mm") is not None]
    return float(np.mean([c["mean_mm"] for c in cuts])) if cuts else None


def _uncertainty(original, M, region: DefectRegion, plane: dict, misfit, rs, section_diff=None) -> dict:
    """How far the substitute may be from the patient's own bone: an error estimate, mm.

    ``plane_spread_mm``: jackknife standard error of where the registered reflection puts the bone
    that becomes the substitute (the registration refitted with each block of matched bone left
    out, :func:`symmetry.jackknife_spread`); it grows with the distance from the bone that fixes
    the plane (a condyle 100 mm behind a short stretch of arch). ``stump_misfit_mm``: RMS misfit of
    the placed mirror on the stumps (the two sides differ there). ``section_difference_mm``
    (:func:`section_difference`): how different the two sides' cross-sections are at the cuts;
    sides that differ there tend to differ in between (on the 14 shared masks it ranks the cases
    by their error better than the other two for lateral and half defects:
    benchmarks/eval_repair.py). ``predicted_error_mm``: the three combined (root sum of squares);
    it is meant to rank cases (which to check), not to be a calibrated error.
    """
    out = {"stump_misfit_mm": misfit, "section_difference_mm": section_diff, "plane_spread_mm": None,
           "plane_spread_p95_mm": None}
    pts, _ = trimesh.sample.sample_surface(original, tol.REPAIR_UNCERTAINTY_SAMPLES, seed=rs.symmetry.seed + 11)
    img = pts @ M[:3, :3].T + M[:3, 3]
    inside = region.contains(img)
    sub = pts[inside]
    if inside.any():
        # how far the substitute reaches from the plane: a turn of the plane by 1 deg moves its
        # far end by 2 sin(1 deg) times this (the reflection turns by twice the plane)
        out["far_end_mm"] = float(np.percentile(np.linalg.norm(img[inside] - np.asarray(plane["point"]), axis=1), 95))
    spread = jackknife_spread(plane, sub) if plane.get("jackknife_transforms") else None
    if spread is not None:
        out.update(plane_spread_mm=float(np.mean(spread)), plane_spread_p95_mm=float(np.percentile(spread, 95)))
    parts = [x for x in (misfit, out["plane_spread_mm"], section_diff) if x is not None]
    out["predicted_error_mm"] = float(np.sqrt(np.sum(np.square(parts)))) if parts else None
    out["method"] = ("jackknife of the symmetry registration (blocks of matched bone left out) at the substitute, "
                     "with the mirror's misfit on the stumps and the difference of the sections at the cuts"
                     if spread is not None else
                     "the mirror's misfit on the stumps and the difference of the sections at the cuts (the plane "
                     "was given: its uncertainty is unknown)")
    return out


#: Where a user gets a mid-sagittal plane when the automatic one is not good enough.
_PLANE_HINT = ("repair.plane.landmarks: three or more midline points of the skull in the CT, such as nasion, "
               "sella and basion")


def _uncertainty_warnings(unc: dict, region: DefectRegion, rs) -> list[dict]:
    from mandible_scaffold.checks import warning

    out = []
    p95 = unc.get("plane_spread_p95_mm")
    if p95 is not None and p95 > tol.REPAIR_PLANE_SPREAD_WARN_MM:
        where = ("the condyle and the far end of the rebuilt half" if region.kind == "one_stump"
                 else "parts of the substitute")
        out.append(warning(
            "repair_plane_uncertain",
            f"the mid-sagittal plane is poorly fixed by the bone that has a mirror partner: refitted without one "
            f"part of it at a time, it moves {where} by {p95:.1f} mm (95th percentile; mean "
            f"{unc['plane_spread_mm']:.1f} mm). Check the repair against the patient's joint and occlusion, or give "
            f"repair.plane (e.g. {_PLANE_HINT}).", serious=False))
    elif region.kind == "one_stump" and rs.plane is None:
        # The jackknife misses part of it: on the shared clinical masks an automatic plane left 13 of
        # 14 whole-half and 10 of 14 ramus repairs off target, with the spread under the bar in 3 and 3
        reach = unc.get("far_end_mm")
        turn = (f"; a turn of the plane by 1 deg moves the far end of the rebuilt bone ({reach:.0f} mm from the "
                f"plane's point) by {2 * np.sin(np.radians(1.0)) * reach:.1f} mm") if reach else ""
        spread = f" (jackknife spread {p95:.1f} mm, 95th percentile)" if p95 is not None else ""
        out.append(warning(
            "repair_plane_one_stump",
            "with one stump the mid-sagittal plane is fitted only to the bone that still has a mirror partner (the "
            f"arch in front of the cut, or the body below a ramus cut), and its turn about the vertical is weakly "
            f"fixed{spread}{turn}. Check the repair against the patient's joint and occlusion, or give repair.plane "
            f"(e.g. {_PLANE_HINT}).", serious=False))
    return out


def _seam(section):
    return (section.point, section.normal, section.centroid, section.radius)


# --------------------------------------------------------------------------- hole filling


def _gap_planes(region: DefectRegion, M):
    """The two faces bounding what the mirror cannot cover, as (point, normal into gap, covered_by_mirror,
    depth mm): a cut is covered where the reflection of the other cut lies more than
    ``tol.REPAIR_MIRROR_COVER_MIN_DEPTH_MM`` inside the region."""
    (pa, na), (pb, nb) = region.planes()
    A, t = np.asarray(M)[:3, :3], np.asarray(M)[:3, 3]
    out = []
    for (p, n), (q, m) in (((pa, na), (pb, nb)), ((pb, nb), (pa, na))):
        mq = A @ q + t           # the other plane, reflected onto this side
        mm = A @ m
        depth = (mq - p) @ n     # how far into the region the mirror's healthy bone reaches
        # a shallower cover is the plane's error, not healthy bone: the reflected face of the other
        # stump, a step at this cut that the loft would start from
        if depth > tol.REPAIR_MIRROR_COVER_MIN_DEPTH_MM and (mq - q) @ m > tol.REPAIR_MIRROR_COVER_MIN_DEPTH_MM:
            mm = mm if (q - mq) @ mm > 0 else -mm
            out.append((mq, unit(mm), True, float(depth)))
        else:
            out.append((p, n, False, float(depth)))
    return out


def _poisson_patch(base: trimesh.Trimesh, loft: trimesh.Trimesh, gap_region, settings):
    """Screened Poisson surface (pymeshlab) on stump points near the gap and loft points in it."""
    import pymeshlab

    pts_b, fb = trimesh.sample.sample_surface(base, 60000, seed=0)
    nb = base.face_normals[fb]
    near = gap_region.contains(pts_b, margin=15.0) if hasattr(gap_region, "contains") else np.ones(len(pts_b), bool)
    pts_l, fl = trimesh.sample.sample_surface(loft, 20000, seed=1)
    nl = loft.face_normals[fl]
    inside_l = gap_region.contains(pts_l) if hasattr(gap_region, "contains") else np.ones(len(pts_l), bool)
    P = np.vstack([pts_b[near], pts_l[inside_l]])
    N = np.vstack([nb[near], nl[inside_l]])
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=P, v_normals_matrix=N))
    ms.generate_surface_reconstruction_screened_poisson(depth=settings.hole_fill.poisson_depth, preclean=True)
    # the surface can come out with a few pinholes (28 boundary edges on a real symphysis gap) and
    # then no closed piece but slivers: close them, or the gap is "filled" by a 0.002 mm^3 fleck
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_close_holes(maxholesize=tol.REPAIR_POISSON_MAX_HOLE_EDGES)
    m = ms.current_mesh()
    pm = trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True)
    comps = pm.split(only_watertight=True)
    if not comps:
        raise QAError("hole filling (poisson): the Poisson surface is not closed; use repair.hole_fill.method = loft")
    pm = max(comps, key=lambda c: c.volume)
    if pm.volume < 0:
        pm.invert()
    return pm


# --------------------------------------------------------------------------- main entry


def _given_plane(original, region: DefectRegion, rs) -> dict:
    """``repair.plane`` (point and normal, or landmarks) as a plane dict, checked against the bone:
    the share of the bone left that mirrors onto bone across it (:func:`symmetry.plane_agreement`)
    must reach ``repair.symmetry.min_inlier_fraction``, the automatic fit's criterion. On the 14
    shared masks the intact mandible's own plane scores 0.82-1.00 with a defect cut out; turned by
    5 deg 0.51-0.78, moved 5 mm 0.20-0.45, read as RAS when it was LPS mostly below 0.35 (not where the
    scan's origin lies on the midline: there the flip leaves the plane in place)."""
    point, normal, info = rs.plane.fitted()
    agree = plane_agreement(original, point, normal, exclude=region, settings=rs.symmetry)
    # the agreement is the given plane's confidence, as the inlier fraction is the fitted one's
    plane = plane_dict(point, normal, **info, agreement=agree, confidence=agree["inlier_fraction"],
                       inlier_fraction=agree["inlier_fraction"], rms_mm=agree["rms_mm"])
    plane["method"] = f"given: {info['given_as']}"
    if agree["inlier_fraction"] < rs.symmetry.min_inlier_fraction:
        other = "RAS" if rs.plane.frame == "LPS" else "LPS"
        raise QAError(f"repair.plane ({info['given_as']}): only {100 * agree['inlier_fraction']:.0f} % of the bone "
                      f"left lies within {agree['inlier_distance_mm']:g} mm of its mirror image across it "
                      f"(repair.symmetry.min_inlier_fraction = {rs.symmetry.min_inlier_fraction:g}), where a "
                      "mid-sagittal plane of this mandible mirrors most of it onto bone. Check that the plane is the "
                      f"midline and that its coordinates are in the frame given (repair.plane.frame = {rs.plane.frame}; "
                      f"if they are {other}, set frame: {other}; 3D Slicer's views show RAS), or drop repair.plane "
                      "to fit it automatically. If the plane is meant (a jaw not symmetric about it), lower "
                      "repair.symmetry.min_inlier_fraction.")
    return plane


def _check_inputs(original, defect_settings, rs) -> None:
    """Refuse what no repair can start from: an empty or open mesh, hole filling with one plane."""
    if not isinstance(original, trimesh.Trimesh) or len(original.faces) == 0:
        raise InputError("repair: the original mandible mesh is empty or not a triangle mesh")
    if not original.is_volume:
        raise InputError("repair: the original mandible mesh is not a closed, consistently oriented volume "
                         f"(watertight={original.is_watertight}); repair the surface stage first")
    if rs.method == "hole_fill" and (defect_settings.planes is None or len(defect_settings.planes) != 2):
        raise ConfigError("repair.method = hole_fill needs two defect.planes (the loft runs between two "
                          "stumps); a one-stump defect or a box is repaired by mirroring (repair.method: mirror)")


def _mid_sagittal_plane(original, region0: DefectRegion, rs, skull=None) -> dict:
    """The plane dict: ``repair.plane`` checked against the bone, or fitted with the region left out;
    for one stump that fit (the arch left) combined with the shape model's plane where
    ``repair.symmetry.shape_model`` asks for it (:func:`repair.plane_sources.one_stump_plane`), then,
    with the CT's ``skull``, corrected by its fossae (:mod:`repair.skull`)."""
    if rs.plane is not None:
        return _given_plane(original, region0, rs)
    try:
        plane = find_symmetry_plane(original, exclude=region0, settings=rs.symmetry)
    except QAError as exc:
        if region0.kind != "one_stump":
            raise
        raise QAError(f"{exc} With one stump the plane can only be fitted to the arch in front of the cut "
                      "(the other half has no partner): give repair.plane (the mid-sagittal plane; "
                      f"e.g. {_PLANE_HINT}) or lower repair.symmetry.min_inlier_fraction after "
                      "checking plane.json and the repair.") from None
    if region0.kind == "one_stump":
        # the arch left and the shape model, combined by their spreads (repair.plane_sources)
        from mandible_scaffold.repair.plane_sources import one_stump_plane

        plane = one_stump_plane(original, region0, plane, rs.symmetry)
    if skull is not None and rs.skull.use:
        # the fossa match starts from the combined plane: the better it is, the nearer the template
        from mandible_scaffold.repair.skull import skull_plane

        plane = skull_plane(original, skull, plane, region0, rs.skull)
    return plane


def _place_mirror(original, defect_settings, rs, plane: dict, region0: DefectRegion, report: dict):
    """The mirror model placed on the stumps (``repair.fit``) and the region rebuilt around it.

    Returns (mirror, M, region): the placed mirror, the 4x4 map that takes the original onto it
    (improper, LPS mm) and the defect region with the mirror's bone taken into account; ``report``
    gets the local registration and the stump fits (``warp``)."""
    M = np.asarray(plane["transform"], float)
    mirror = transform_mesh(original, M)
    one_stump = region0.kind == "one_stump"
    if rs.fit == "none":
        report["local_registration"] = "not used (repair.fit = none: the plain reflection)"
    elif one_stump:
        # One stump cannot fix a rotation: a rigid re-fit on it swings the far end (the condyle)
        # out of its joint. The plain reflection places it; the warp only closes the seam.
        report["local_registration"] = "not used (one stump)"
    elif rs.fit in ("rigid", "warp") and rs.local_registration_mm > 0:
        # two stumps: the rigid re-fit on both places the segment; the warp then bends it onto each
        T, info = local_register(mirror, original, region0, rs.local_registration_mm, rs)
        mirror = transform_mesh(mirror, T)
        M = T @ M
        report.update(info)
    region = build_region(original, defect_settings, plane, extra=[mirror], hole_fill=rs.hole_fill)
    if region.kind in ("planes", "one_stump") and (rs.fit == "warp" or (one_stump and rs.fit == "rigid")):
        mirror, winfo = warp_to_stumps(mirror, original, region, rs)
        report["warp"] = winfo
        if one_stump and rs.skull.place_condyle and (plane.get("skull") or {}).get("used"):
            mirror, report["condyle_placement"] = _place_condyle(mirror, region, plane, rs, winfo.get("blend_mm"))
        region = build_region(original, defect_settings, plane, extra=[mirror], hole_fill=rs.hole_fill)
    elif region.kind in ("planes", "one_stump"):
        # not applied, but how far the placed mirror misses each stump is the repair's confidence
        report["warp"] = {"stumps": [_stump_fit(mirror, original, sec, rs, rs.warp_fit_mm)[1]
                                     for sec in region.sections], "warp": f"not applied (repair.fit = {rs.fit})"}
        if region.kind == "planes" and rs.fit == "rigid" and region.position in (1, 2):
            mirror, report["warp"]["section_morph"] = _morph_at_both_cuts(mirror, region, rs)
            region = build_region(original, defect_settings, plane, extra=[mirror], hole_fill=rs.hole_fill)
        elif region.kind == "planes":
            # no morph (a gap across the midline is bridged; repair.fit none keeps the reflection): the
            # mirror still shows how different the two sides are at each cut, for the confidence
            report["warp"]["section_compare"] = [_section_morph(np.asarray(mirror.vertices, float), mirror.faces,
                                                                sec)[1] for sec in region.sections]
    return mirror, M, region


def _place_condyle(mirror, region: DefectRegion, plane: dict, rs, blend_mm=None):
    """With a CT and one stump: the mirror's ramus bent so its condyle goes to where the fossa puts it
    (:mod:`repair.condyle`), or the mirror unchanged with the reason. The field starts where the seam's
    fade (the warp's ``blend_mm``) ends, so the seam and the section morph do not move.

    Returns (mirror, info): ``info`` for ``plane.json`` → ``skull.placement``: ``applied``, the offset
    (mm, LPS vector and length), ``start_mm`` / ``full_mm`` (surface distance from the cut where the
    field starts and where it is full), ``max_gradient``, ``folds``, the condyle before and after and
    the residual to the fossa's; ``reason`` when not applied."""
    from mandible_scaffold.repair.condyle import check_field, condyle_field
    from mandible_scaffold.repair.posture import condyle_centre

    target = np.asarray(plane["skull"]["fossa"]["expected_condyle_mm"], float)
    sec = region.sections[0]
    info: dict = {"applied": False, "expected_condyle_mm": target.tolist(),
                  "bounds": {"max_offset_mm": tol.SKULL_PLACE_MAX_OFFSET_MM, "max_gradient": tol.SKULL_PLACE_MAX_GRADIENT,
                             "min_bend_mm": tol.SKULL_PLACE_MIN_BEND_MM}}
    c = condyle_centre(mirror, plane, region.side)
    if c is None:
        info["reason"] = f"no condyle found on the mirror's {region.side} side"
        return mirror, info
    offset = target - c
    n = unit(plane["normal"])
    lateral = float(offset @ n) * (1.0 if region.side == "left" else -1.0) * (1.0 if n[0] >= 0 else -1.0)
    info["offset_lateral_mm"] = lateral          # +: away from the midline
    if not rs.skull.place_lateral:
        # the plane fixes the condyle's distance from the midline by symmetry; the fossa its height and depth
        offset = offset - (offset @ n) * n
    info.update(condyle_before_mm=c.tolist(), offset_mm=offset.tolist(), offset_length_mm=float(np.linalg.norm(offset)))
    v = np.asarray(mirror.vertices, float)
    start = float(blend_mm) if blend_mm else max(tol.REPAIR_SECTION_MORPH_MIN_BLEND_MM, rs.warp_blend_mm)
    disp, finfo = condyle_field(v, mirror.faces, (v - sec.point) @ unit(sec.normal), c, offset, start)
    info.update(finfo)
    if disp is None:
        return mirror, info
    why = check_field(info["offset_length_mm"], finfo["max_gradient"])
    if why:
        info["reason"] = why
        return mirror, info
    disp, info["folds"] = unfold(v, mirror.faces, disp)
    bent = mirror.copy()
    bent.vertices = v + disp
    if info["folds"]["turned_over_after"] or not bent.is_volume or bent.volume <= 0:
        info["reason"] = "the bend would fold the mirror's surface"
        return mirror, info
    after = condyle_centre(bent, plane, region.side)
    info.update(applied=True, condyle_after_mm=None if after is None else after.tolist(),
                residual_mm=None if after is None else float(np.linalg.norm(after - target)))
    return bent, info


def _placement_warning(info: dict) -> Optional[dict]:
    """The note ``repair_condyle_not_placed`` when the condyle was to be placed but was not."""
    from mandible_scaffold.checks import warning

    if info.get("applied"):
        return None
    return warning("repair_condyle_not_placed", f"the rebuilt condyle was not bent into the fossa the CT shows: "
                   f"{info.get('reason', 'unknown reason')}. It stays at the plane's reflection "
                   f"({_fmt_mm(info.get('offset_length_mm'))} from where the fossa puts it); look at it against "
                   "the joint in the CT before printing, or give repair.plane.", serious=False)


def _fmt_mm(x) -> str:
    return "?" if x is None else f"{x:.1f} mm"


def _confidence_and_branch(original, M, region: DefectRegion, plane: dict, rs, report: dict) -> tuple[dict, str]:
    """The plane with its uncertainty and warnings, and the method: mirror or hole filling.

    ``report`` gets the stump misfit, the branch (why that method, by what margin), the plane,
    position, side, method and region."""
    misfit = [st["rms_before_mm"] for st in report.get("warp", {}).get("stumps", []) if "rms_before_mm" in st]
    report["stump_misfit_mm"] = float(np.mean(misfit)) if misfit else None
    plane = dict(plane)
    plane["uncertainty"] = _uncertainty(original, M, region, plane, report["stump_misfit_mm"], rs,
                                        section_difference(report.get("warp", {})))
    warns = _uncertainty_warnings(plane["uncertainty"], region, rs) + _morph_warnings(report.get("warp", {}))
    if warns:
        plane["warnings"] = list(plane.get("warnings") or []) + warns
    position = region.position
    method = rs.method if rs.method != "auto" else ("mirror" if position in (1, 2) else "hole_fill")
    if region.kind == "planes":
        _, margin = mirror_margin(region, plane)
        report["branch"] = {
            "method": method, "margin_mm": margin, "chosen_by": "repair.method" if rs.method != "auto" else "auto",
            "rule": "mirror where the mirror image of healthy bone covers both cut faces (margin: clearance of the "
                    "cut face nearest the mid-sagittal plane; negative: how far the cuts reach across it, hole "
                    "filling for what the mirror does not cover)"}
    else:
        report["branch"] = {"method": method, "margin_mm": None, "chosen_by": "auto" if rs.method == "auto" else
                            "repair.method", "rule": "one stump or a box: mirror (the side of the defect)"}
    report.update(plane={k: v for k, v in plane.items()}, position=position, side=region.side, method=method,
                  region_volume_mm3=region.volume, region_info=region.info)
    return plane, method


def _seams_of(region: DefectRegion) -> list:
    """Where the substitute meets the bone left: (point, normal, centre, radius) per cut, or the six
    faces of a box."""
    if region.kind != "box":
        return [_seam(s) for s in region.sections]
    c = 0.5 * (region.box[0] + region.box[1])
    r = float(np.linalg.norm(region.box[1] - region.box[0]) / 4)
    return [(c + sgn * np.eye(3)[k] * (region.box[1][k] - region.box[0][k]) / 2, np.eye(3)[k], c, r)
            for k in range(3) for sgn in (-1, 1)]


def _mirror_union(A, mm, grown, report: dict):
    """Positions 1, 2: (original − region) ∪ (mirror ∩ grown region); (shell, lost mm³, pieces)."""
    B = mm ^ grown
    check_manifold(B, "mirror inside the region")
    if B.volume() < 1.0:
        raise QAError("repair (mirror): the mirror model has no bone inside the defect region; the "
                      "defect may cross the midline (use repair.method = hole_fill) or the plane is wrong")
    U = A + B
    check_manifold(U, "repair union")
    shell, lost, ncomp = _largest_shell(U, "repair (mirror)", B.volume(), "repair.plane / repair.symmetry")
    report.update(substitute_volume_mm3=float(B.volume()))
    return shell, lost, ncomp


def _hole_fill_union(A, mm, grown, region: DefectRegion, M, defect_settings, rs, seams: list, report: dict,
                     plane: dict | None = None):
    """Position 3: the mirror where it covers, the rest bridged between the gap's stumps (loft, or a
    Poisson surface on it); appends the covered gaps' seams to ``seams``; (shell, lost mm³, pieces)."""
    if region.kind != "planes":
        raise ConfigError("repair.method = hole_fill needs two defect.planes (the loft runs between two "
                          "stumps); a one-stump defect or a box is repaired by mirroring (repair.method: mirror)")
    # 1. what the mirror covers: mirrored bone whose source is healthy, where it meets the stump
    gaps = _gap_planes(region, M)
    steps = [None] * len(gaps)
    if any(g[2] for g in gaps):
        stumps, mirror = to_trimesh(A), to_trimesh(mm)
        steps = [_cover_step(stumps, mirror, region.sections[k], defect_settings) if g[2] else None
                 for k, g in enumerate(gaps)]
    def uncover(k):        # the fill starts from the stump's own cut
        gaps[k] = (*region.planes()[k], False, gaps[k][3])

    for k, step in enumerate(steps):
        if step is not None and not step <= tol.REPAIR_MIRROR_COVER_MAX_STEP_MM:
            uncover(k)
    pieces = [A]
    if sum(g[2] for g in gaps) > 0:
        Mr = _manifold_transform(region.manifold, M)
        B, held = _covers_kept((mm ^ grown) - Mr, region, [g[2] for g in gaps])
        for k, g in enumerate(gaps):
            if g[2] and not held[k]:       # its bone went with a dropped cut's piece
                uncover(k)
        if any(held):
            check_manifold(B, "mirror cover")
            pieces.append(B)
            report["mirror_cover_volume_mm3"] = float(B.volume())
    base_m = check_manifold(pieces[0] + pieces[1] if len(pieces) > 1 else pieces[0], "stumps with mirror cover")
    base = to_trimesh(base_m)
    # 2. the rest: a loft between the gap's two stump sections
    secs = []
    for k, (p, n, cov, depth) in enumerate(gaps):
        secs.append(stump_section(base, p, n, k, defect_settings, tangent_length=rs.hole_fill.tangent_length_mm,
                                  what="hole filling: gap stump"))
        if cov:
            seams.append(_seam(secs[-1]))
    hf = rs.hole_fill
    sw = sweep_sections(secs[0], secs[1], n_sections=hf.n_sections, n_points=hf.n_points,
                        extend=(1.5, 1.5), shrink_ends=0.2, plane_frames=tol.LOFT_PLANE_FRAMES)
    loft = loft_mesh(sw)
    report["loft"] = {"length_mm": float(np.sum(np.linalg.norm(np.diff(sw.curve, axis=0), axis=1))),
                      "watertight": bool(loft.is_volume), "volume_mm3": float(loft.volume)}
    if not loft.is_volume:
        raise QAError("hole filling: the loft between the stumps is not a closed volume (self-intersecting "
                      "sections?); try fewer repair.hole_fill.n_points or check the planes")
    patch = to_manifold(loft, "loft")
    method = hf.method
    if method == "shape_model":
        try:
            patch = _shape_model_patch(base, region, secs, sw, defect_settings, rs, report, plane=plane)
            if patch.volume() < 0.5 * loft.volume:
                raise QAError(f"hole filling (shape_model): the fitted mandible fills only {patch.volume():.0f} mm³ of "
                              f"the gap (the loft: {loft.volume:.0f} mm³)")
        except (QAError, InputError) as e:
            # the loft is a repair too (the chin's measures a little worse, docs/repair.md): the case
            # goes on with it, and says so, rather than stopping
            from mandible_scaffold.checks import warning

            why = str(e).split("; use repair.hole_fill")[0]
            patch, method = to_manifold(loft, "loft"), "loft"
            report["shape_model"] = {"fit": hf.shape_model_fit, "failed": why}
            report["plane"]["warnings"] = list(report["plane"].get("warnings") or []) + [warning(
                "hole_fill_fell_back_to_loft", f"{why}: the gap was bridged by the plain loft between the stumps instead "
                f"(repair.hole_fill.method: shape_model, shape_model_fit: {hf.shape_model_fit}); look at the chin, or "
                "set repair.hole_fill.method: loft to silence this", serious=False)]
    elif method == "poisson":
        pm = _poisson_patch(base, loft, region, rs)
        patch = to_manifold(pm, "poisson surface") ^ grown
        check_manifold(patch, "poisson patch")
        report["poisson_volume_mm3"] = float(patch.volume())
        if patch.volume() < 0.5 * loft.volume:
            raise QAError(f"hole filling (poisson): the Poisson surface fills only {patch.volume():.0f} mm³ of "
                          f"the gap (the loft: {loft.volume:.0f} mm³); use repair.hole_fill.method = loft")
    U = base_m + patch
    check_manifold(U, "repair union")
    shell, lost, ncomp = _largest_shell(U, "repair (hole filling)", patch.volume(), "defect.planes")
    report.update(gap_planes=[{"point": g[0].tolist(), "normal": g[1].tolist(), "mirror_covered": g[2],
                               "mirror_depth_mm": g[3], "mirror_step_mm": st} for g, st in zip(gaps, steps)],
                  hole_fill_method=method)
    return shell, lost, ncomp


def _cover_step(stumps: trimesh.Trimesh, mirror: trimesh.Trimesh, section, defect_settings) -> Optional[float]:
    """The step (mm) where the mirror's cover would meet a stump (issue 27's sense, as
    ``benchmarks/eval_repair.seam_steps`` measures a repair): the largest distance, either way,
    between the stump's section ``REPAIR_COVER_STEP_HALF_MM`` behind the cut and the mirror's as far
    into the gap, both projected onto the cut's plane; None when either has no section there near
    the stump's centroid."""
    n, p, h = unit(section.normal), np.asarray(section.point, float), tol.REPAIR_COVER_STEP_HALF_MM
    loops = []
    for mesh, at in ((stumps, p - h * n), (mirror, p + h * n)):
        lp = pick_loop(section_loops(mesh, at, n), section.centroid, n, defect_settings.max_point_distance_mm)
        if lp is None:
            return None
        loops.append(lp - np.outer((lp - p) @ n, n))
    a, b = loops
    return float(max(loop_gaps(a, b).max(), loop_gaps(b, a).max()))


def _covers_kept(cover, region: DefectRegion, kept: list):
    """Of the mirror's cover (Manifold: all its healthy-sourced bone in the region), the pieces at the
    cuts whose cover is kept (``kept[k]``): each piece goes with the cut it lies nearest to (its
    vertices' centroid's depth past that cut's plane). A dropped cut's piece would put the other
    side's face where the fill starts from the stump. Returns (Manifold, [cut k has a piece])."""
    import manifold3d as m3

    planes = region.planes()
    keep, held = [], [False] * len(planes)
    for piece in cover.decompose():
        c = np.asarray(piece.to_mesh().vert_properties, float)[:, :3].mean(axis=0)
        k = int(np.argmin([(c - p) @ n for p, n in planes]))
        if kept[k]:
            keep.append(piece)
            held[k] = True
    return (m3.Manifold.batch_boolean(keep, m3.OpType.Add) if keep else m3.Manifold()), held


def _shape_model_patch(base: trimesh.Trimesh, region: DefectRegion, secs, sw, defect_settings, rs, report: dict,
                       plane: dict | None = None):
    """The gap filled by the loft between the patient's stumps plus what a chin adds to a loft.

    ``repair.hole_fill.shape_model_fit`` says whose chin: ``modes`` or ``mean``, the statistical
    shape model (:mod:`repair.shape_model`) fitted to the bone left (the stumps and the mirror's
    cover, without the region and ``tol.SHAPE_MODEL_FIT_MARGIN_MM`` around it, so no cut face), cut
    by the same gap planes and lofted between its own stump sections exactly as the patient's are
    (:func:`defect.sweep_sections`); ``atlas``, the median over the clinical shapes of
    :mod:`repair.symphysis_atlas`, each cut where its arch lies as far from its own mid-sagittal
    plane as the patient's stumps lie from ``plane`` (:func:`_atlas_residual`). What the shape has and its own loft
    lacks, section by section (the symphysis's height, the mental protuberance, the lingual
    contour), is the residual (:func:`_model_residual`). Added to the patient's loft ``sw`` in each
    section's own frame, it gives the chin relative to the stumps, while the sections at the cuts
    stay the stumps' own (the residual is zero there): no step. Returns the patch (Manifold, closed)."""
    from mandible_scaffold.repair.defect import Sweep

    hf = rs.hole_fill
    if hf.shape_model_fit == "atlas":
        if plane is None:
            raise ConfigError("repair.hole_fill.shape_model_fit = atlas needs the mid-sagittal plane")
        residual, info = _atlas_residual(base, secs, plane, defect_settings, rs)
    else:
        residual, info = _fitted_instance_residual(base, region, secs, defect_settings, rs)
    if not tol.LOFT_PLANE_FRAMES:      # the residual is carried in the planar sections' frames
        sw = sweep_sections(secs[0], secs[1], n_sections=hf.n_sections, n_points=hf.n_points, extend=(1.5, 1.5),
                            shrink_ends=0.2, plane_frames=True)
    fa, fb = _ring_frames(secs[0], secs[1], sw.params)
    ends, cut_face_mm, cut_face_used = _cut_face_residual(base, sw, secs)
    # carried onto the patient's rings, a residual matched by arc length on another shape can slide
    # round a ring and fold it (a crossing sheet over a dozen sections in 13 of 56 real-mask
    # repairs): smoothed more around the sections, then damped, until the fill does not cross
    smooth = tol.SHAPE_MODEL_RESIDUAL_SMOOTH
    for attempt in range(tol.SHAPE_MODEL_UNFOLD_ROUNDS + 1):
        res, rinfo = residual(smooth, ends)
        half = tol.SHAPE_MODEL_UNFOLD_ROUNDS // 2
        damp = 0.0 if attempt == tol.SHAPE_MODEL_UNFOLD_ROUNDS else 0.5 ** max(0, attempt - half)
        rings = sw.rings + damp * (res[:, :, :1] * fa[:, None, :] + res[:, :, 1:2] * fb[:, None, :])
        fill = loft_mesh(Sweep(rings, sw.curve, sw.params))
        crossing = int(self_intersecting_faces(fill.vertices, fill.faces).sum()) if fill.is_volume else -1
        if crossing == 0:
            break
        smooth = (smooth[0], 2.0 * smooth[1])
    rinfo.update(cut_face_offset_mm=[None if x is None else round(x, 3) for x in cut_face_mm],
                 cut_face_used=cut_face_used,
                 crossing_faces=crossing, around_smoothing_points=smooth[1], residual_damping=damp,
                 unfold_attempts=attempt)
    if not fill.is_volume:
        raise QAError("hole filling (shape_model): the loft with the shape model's residual is not a closed volume "
                      "(its sections cross); use repair.hole_fill.method = loft")
    patch = to_manifold(fill, "shape model loft")
    report["shape_model"] = {**info, **rinfo, "fit": hf.shape_model_fit, "volume_mm3": float(patch.volume())}
    return patch


def _fitted_instance_residual(base: trimesh.Trimesh, region: DefectRegion, secs, defect_settings, rs):
    """``(residual(smooth) -> (res, info), fit info)`` of the shape model fitted to the bone left
    (``shape_model_fit`` modes or mean; see :func:`_shape_model_patch`)."""
    from mandible_scaffold.repair import shape_model as sm

    model = sm.load_model()
    margin = tol.SHAPE_MODEL_FIT_MARGIN_MM
    pts, _ = trimesh.sample.sample_surface(base, tol.SHAPE_MODEL_FIT_POINTS, seed=rs.symmetry.seed + 21)
    pts = pts[~region.contains(pts, margin=margin)]
    X, info = sm.fit_model(model, pts, excluded=lambda x: region.contains(x, margin=margin),
                           fit_modes=rs.hole_fill.shape_model_fit == "modes")
    inst = trimesh.Trimesh(X, model.faces, process=False)
    if not inst.is_volume:
        raise QAError("hole filling (shape_model): the fitted mandible is not a closed volume; use "
                      "repair.hole_fill.method = loft")
    # the model's vertices lie ~2.8 mm apart: its sections are polygons whose corners would print as
    # facets; the residual is taken on the Loop-subdivided instance (both its sections and its own
    # loft, so what subdivision shrinks cancels)
    v, f = trimesh.remesh.subdivide_loop(inst.vertices, inst.faces, iterations=tol.SHAPE_MODEL_SUBDIVISIONS)
    inst = trimesh.Trimesh(v, f, process=False)
    hf = rs.hole_fill
    isecs = [stump_section(inst, s.point, s.normal, k, defect_settings, tangent_length=hf.tangent_length_mm,
                           what="hole filling (shape_model): the fitted mandible's section at gap stump")
             for k, s in enumerate(secs)]
    isw = sweep_sections(isecs[0], isecs[1], n_sections=hf.n_sections, n_points=hf.n_points,
                         extend=(1.5, 1.5), shrink_ends=0.2, plane_frames=True)
    info["fit_points"] = int(len(pts))
    raw, raw_info = _raw_residual(inst, isw, isecs)

    def residual(smooth, ends=None):
        res = _smooth_residual(raw, isw.params, smooth, ends)
        return res, {**raw_info, **_residual_size(res, isw.params)}

    return residual, info


def _atlas_residual(base: trimesh.Trimesh, secs, plane: dict, defect_settings, rs):
    """``(residual(smooth) -> (res, info), info)``: the median, over the shapes of
    :mod:`repair.symphysis_atlas` (each also mirrored), of what each shape's own chin adds to its own
    loft across the patient's gap. The gap is placed on each shape where its arch centreline is as
    far from its mid-sagittal plane as the patient's stump sections' centroids are from ``plane``
    (:func:`symphysis_atlas.arcs_at_offsets`), perpendicular to its arch. A shape whose
    sections the gap's planes do not meet is skipped (counted). Each shape's residual is scaled by
    the patient's stump sections' RMS radius over the shape's own (a larger jaw, a larger chin). The
    median, not the mean: where the chins differ (their heights over the parasymphyses span -4 to
    +12 mm on the shared masks), a mean smooths the protuberance away."""
    import time

    from mandible_scaffold.repair import symphysis_atlas as sa
    from mandible_scaffold.repair.arch import mandible_frame

    t0 = time.perf_counter()
    e_lr = mandible_frame(plane)[0]
    offsets = [float((s.centroid - np.asarray(plane["point"], float)) @ e_lr) for s in secs]
    hf = rs.hole_fill
    shapes = sa.load_atlas()
    cuts, skipped = [], []
    for sh in shapes:
        try:
            planes = sa.cut_planes(sh, sa.arcs_at_offsets(sh.line, offsets))
            isecs = [stump_section(sh.mesh, p, n, k, defect_settings, tangent_length=hf.tangent_length_mm,
                                   what=f"hole filling (atlas): {sh.name} at gap stump") for k, (p, n) in enumerate(planes)]
            isw = sweep_sections(isecs[0], isecs[1], n_sections=hf.n_sections, n_points=hf.n_points,
                                 extend=(1.5, 1.5), shrink_ends=0.2, plane_frames=True)
            raw, _ = _raw_residual(sh.mesh, isw, isecs)
            # a chin grows with the jaw: the shape's residual is scaled by the patient's stump sections'
            # size over the shape's own at the same cuts
            size = float(np.mean([s.radius for s in secs]) / np.mean([s.radius for s in isecs]))
            cuts.append((sh, isw, size * raw, size))
        except ScaffoldError as e:
            skipped.append(f"{sh.name}: {str(e).splitlines()[0][:160]}")
    if len(cuts) < tol.ATLAS_MIN_SHAPES:
        raise QAError(f"hole filling (atlas): only {len(cuts)} of {len(shapes)} atlas shapes could be cut across this gap "
                      f"(cuts {offsets[0]:+.1f} / {offsets[1]:+.1f} mm from the mid-sagittal plane; at least "
                      f"{tol.ATLAS_MIN_SHAPES} needed); use repair.hole_fill.shape_model_fit = modes or method = loft")
    info = {"atlas_shapes": len(cuts), "atlas_skipped": skipped, "cut_offsets_mm": [round(a, 2) for a in offsets],
            "atlas_size_ratio_median": float(np.median([c[3] for c in cuts]))}

    def residual(smooth, ends=None):
        per = np.stack([_smooth_residual(raw, isw.params, smooth, ends) for _, isw, raw, _ in cuts])
        res = np.median(per, axis=0)
        return res, {**_residual_size(res, cuts[0][1].params), "atlas_spread_mm": float(np.median(np.std(per, axis=0))),
                     "atlas_seconds": time.perf_counter() - t0}

    return residual, info


def _ring_frames(sec_a, sec_b, params) -> tuple[np.ndarray, np.ndarray]:
    """The in-plane axes (u "up", w) (n, 3) of the planar sections of :func:`defect.sweep_sections`
    with ``plane_frames`` at curve parameters ``params`` (n,): the normal turns from the first cut's
    to the second's by the sweep's smoothstep, u is superior projected into the section's plane."""
    sc = np.clip(np.asarray(params, float), 0, 1)
    h = 3 * sc ** 2 - 2 * sc ** 3
    N = unit((1 - h)[:, None] * unit(sec_a.normal) - h[:, None] * unit(sec_b.normal))
    zup = np.array([0.0, 0.0, 1.0])
    ref = np.where(np.abs(N @ zup)[:, None] > 0.9, np.array([0.0, -1.0, 0.0]), zup)
    u = unit(ref - np.sum(ref * N, axis=1, keepdims=True) * N)
    return u, np.cross(N, u)


def _model_residual(inst: trimesh.Trimesh, isw, isecs, smooth=tol.SHAPE_MODEL_RESIDUAL_SMOOTH) -> tuple[np.ndarray, dict]:
    """What the fitted instance has and its own loft ``isw`` lacks, per section: (n_sections,
    n_points, 2) in-plane offsets (u, w; mm) of the instance's section in each of the loft's section
    planes from the loft's ring there, both resampled alike (start on the +u ray, by arc length).
    Zero beyond the stumps and, by a correction linear along the curve, at both cuts; smoothed
    along and around the sections (``smooth``: sigmas, sections and points) so no facet of the model's
    mesh remains. A section the instance lacks (a plane that misses it) takes its neighbours'."""
    raw, info = _raw_residual(inst, isw, isecs)
    res = _smooth_residual(raw, isw.params, smooth)
    return res, {**info, **_residual_size(res, isw.params)}


def _residual_size(res: np.ndarray, params: np.ndarray) -> dict:
    """The residual's largest and mean offset (mm), the mean over the sections between the cuts."""
    mag = np.linalg.norm(res, axis=2)
    return {"residual_max_mm": float(mag.max()),
            "residual_mean_mm": float(mag[(params >= 0) & (params <= 1)].mean())}


def _section_offsets(mesh: trimesh.Trimesh, sw, secs, k: int, shift: float = 0.0):
    """(n_points, 2) in-plane offsets (u, w; mm) of ``mesh``'s section in the plane of the loft
    ``sw``'s ring ``k`` (moved ``shift`` mm along its normal) from that ring, both resampled alike
    (start on the +u ray, by arc length); None where the plane misses ``mesh``."""
    from mandible_scaffold.repair.defect import _local_coords, pick_loop

    u, w = _ring_frames(secs[0], secs[1], sw.params[k:k + 1])
    u, w = u[0], w[0]
    N = np.cross(u, w)
    c = sw.curve[k] + shift * N
    loops = section_loops(mesh, c, N)
    lp = pick_loop(loops, c, N, 2.0 * max(s.radius for s in secs)) if loops else None
    if lp is None:
        return None
    loft = sw.rings[k] - sw.curve[k]
    own = _local_coords(lp, c, N, u, w, sw.rings.shape[1])[:, :2]
    return own - np.c_[loft @ u, loft @ w]


def _cut_face_residual(base: trimesh.Trimesh, sw, secs) -> tuple[np.ndarray, list, list]:
    """(2, n_points, 2): what the patient's own bone at each cut adds to the loft's end ring there
    (:func:`_section_offsets` ``tol.SHAPE_MODEL_CUT_FACE_SHIFT_MM`` into the stump). The loft's ends
    are the stumps' sections ``tol.DEFECT_SECTION_OFFSET_MM`` behind the cuts, and near the midline
    the bone changes fast (the canine eminence, the chin's rise): a shape's residual made zero at its
    cuts threw that difference away (a clinical mask cut 40 mm across and rebuilt from an atlas of
    its own surface came out 2.59 mm short at the symphysis; with the patient's own difference at the
    cuts, 0.71 mm). The fill then meets the stump's real cut face.

    Zeros at a cut where no section is found, or where it lies more than
    ``tol.SHAPE_MODEL_CUT_FACE_MAX_MM`` from the loft's end ring: that is another loop, not the same
    bone a millimetre on (the sample phantom's stump keeps its tooth band in the section behind the
    cut and not at it, which dropped the fill's top 5-6 mm below the stumps). Also returns the largest
    offset at each cut (mm; None: no section) and whether each cut's section was used."""
    inner = np.flatnonzero((sw.params >= 0) & (sw.params <= 1))
    out = np.zeros((2, sw.rings.shape[1], 2))
    largest, used = [], []
    for j, (k, sign) in enumerate(((inner[0], -1.0), (inner[-1], 1.0))):
        off = _section_offsets(base, sw, secs, int(k), sign * tol.SHAPE_MODEL_CUT_FACE_SHIFT_MM)
        big = None if off is None else float(np.linalg.norm(off, axis=1).max())
        largest.append(big)
        used.append(big is not None and big <= tol.SHAPE_MODEL_CUT_FACE_MAX_MM)
        if used[-1]:
            out[j] = off
    return out, largest, used


def _raw_residual(inst: trimesh.Trimesh, isw, isecs) -> tuple[np.ndarray, dict]:
    """The residual of :func:`_model_residual` before the end correction and smoothing: (n_sections,
    n_points, 2), zero beyond the stumps, a missed section filled from its nearest found one."""
    ns, npnt, _ = isw.rings.shape
    res = np.zeros((ns, npnt, 2))
    inner = np.flatnonzero((isw.params >= 0) & (isw.params <= 1))
    found = np.zeros(ns, bool)
    for k in inner:
        off = _section_offsets(inst, isw, isecs, int(k))
        if off is None:
            continue
        res[k] = off
        found[k] = True
    if not found[inner].any():
        raise QAError("hole filling (shape_model): the fitted mandible has no section in the gap; use "
                      "repair.hole_fill.method = loft")
    missing = inner[~found[inner]]
    for k in missing:          # a plane that misses the instance: its nearest found neighbours
        near = inner[found[inner]]
        res[k] = res[near[np.argmin(np.abs(near - k))]]
    return res, {"sections_missed": int(len(missing)),
                 "end_mismatch_mm": float(max(np.abs(res[inner[0]]).max(), np.abs(res[inner[-1]]).max()))}


def _smooth_residual(raw: np.ndarray, params: np.ndarray, smooth, ends=None) -> np.ndarray:
    """``raw`` (:func:`_raw_residual`) made equal at both cuts to ``ends`` ((2, n_points, 2), the
    patient's own :func:`_cut_face_residual`; zeros: None) by a correction linear along the curve,
    then smoothed along and around the sections (``smooth``: Gaussian sigmas, in sections and in
    points) and corrected again, so the sections at the cuts are the stumps' own there."""
    from scipy.ndimage import gaussian_filter1d

    inner = np.flatnonzero((params >= 0) & (params <= 1))
    s = params[inner][:, None, None]
    e0, e1 = (np.zeros_like(raw[0]), np.zeros_like(raw[0])) if ends is None else ends

    def to_ends(r):
        return r - (1 - s) * (r[0] - e0) - s * (r[-1] - e1)

    along, around = smooth
    res = raw.copy()
    sm_ = gaussian_filter1d(gaussian_filter1d(to_ends(res[inner]), around, axis=1, mode="wrap"), along, axis=0,
                            mode="constant")          # zero beyond the cuts, as the residual is
    res[inner] = to_ends(sm_)
    return res


def _smoothed_repair(shell, seams: list, rs, report: dict) -> tuple[trimesh.Trimesh, int]:
    """The union's shell with its seams smoothed, checked closed; a warning when it crosses itself."""
    rep = to_trimesh(shell)
    rep, nsm = smooth_seams(rep, seams, rs.seam_width_mm, rs.seam_iterations)
    if not rep.is_volume:
        raise QAError("repair: the repaired model is not a closed volume after seam smoothing; "
                      "lower repair.seam_iterations or repair.seam_width_mm")
    crossing = int(self_intersecting_faces(rep.vertices, rep.faces).sum())
    report["self_intersecting_faces"] = crossing
    if crossing:
        from mandible_scaffold.checks import warning

        report["plane"]["warnings"] = list(report["plane"].get("warnings") or []) + [warning(
            "repair_self_intersecting", f"the repaired model crosses itself at {crossing} faces (a fold the warp, the "
            "section morph or the seam smoothing left): it is closed, but a Boolean on it and the printed part carry "
            "the fold; look at the repair at the seams, and lower repair.seam_iterations or use repair.fit: none",
            serious=False)]
    return rep, nsm


def repair_model(original: trimesh.Trimesh, defect_settings, repair_settings=None, skull=None):
    """Repair model of a mandible with a defect.

    Parameters
    ----------
    original : trimesh.Trimesh
        Closed mandible mesh, LPS mm, with the defect (bone may or may not be missing in it).
    defect_settings : config.DefectSettings
    repair_settings : config.RepairSettings
    skull : ct.volume.Volume, optional
        The case's CT (HU, LPS): for a one-stump defect its glenoid fossae correct the plane
        (``repair.skull``, :mod:`repair.skull`). None (a mask or mesh input): the bone left alone.

    Returns
    -------
    (repair, mirror, report) : (trimesh.Trimesh, trimesh.Trimesh, dict)
        ``report`` holds the plane dict, position (1 left, 2 right, 3 midline), method chosen,
        volumes and QA numbers.
    """
    from mandible_scaffold.config import RepairSettings

    rs = repair_settings or RepairSettings()
    _check_inputs(original, defect_settings, rs)
    # A segmental defect leaves two shells (main part and the separated stump); every shell is kept
    # and must be reattached by the substitute (else _largest_shell stops with an error).
    report: dict = {"original_shells": int(len(original.split(only_watertight=False)))}
    region0 = build_region(original, defect_settings, None, hole_fill=rs.hole_fill)
    plane = _mid_sagittal_plane(original, region0, rs, skull=skull)
    mirror, M, region = _place_mirror(original, defect_settings, rs, plane, region0, report)
    if "condyle_placement" in report:
        # plane.json -> skull.placement: what the bend did (or why not), beside the fossa it aimed at
        plane = {**plane, "skull": {**plane["skull"], "placement": report["condyle_placement"]}}
        note = _placement_warning(report["condyle_placement"])
        if note:
            plane["warnings"] = list(plane.get("warnings") or []) + [note]
    plane, method = _confidence_and_branch(original, M, region, plane, rs, report)

    om = to_manifold(original, "original mesh")
    mm = to_manifold(mirror, "mirror model")
    A = om - region.manifold
    check_manifold(A, "original outside the region")
    seams = _seams_of(region)
    grown = check_manifold(region.grown(rs.overlap_mm), "grown region")
    if method == "mirror":
        shell, lost, ncomp = _mirror_union(A, mm, grown, report)
    else:
        shell, lost, ncomp = _hole_fill_union(A, mm, grown, region, M, defect_settings, rs, seams, report,
                                              plane=plane)
    rep, nsm = _smoothed_repair(shell, seams, rs, report)
    report.update(repair_volume_mm3=float(rep.volume), original_volume_mm3=float(original.volume),
                  discarded_volume_mm3=lost, n_components_before_keep=ncomp, seam_vertices_smoothed=nsm,
                  watertight=bool(rep.is_watertight), mirror_transform=M.tolist())
    return rep, mirror, report
