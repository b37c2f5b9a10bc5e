"""How plausible a mandible mask is: a score, its reasons, and a refusal below a threshold.

Every later stage inherits the segmentation's errors silently, so the segmentation judges its own
result by what any adult mandible has, measured in the frame of the mean mandible fitted to the
mask (:mod:`mandible_scaffold.segmentation.shape_prior`):

``volume``
    the mask's volume against the adult range ``QUALITY_VOLUME_CM3``;
``shape``
    agreement (Dice) of the mask with the mean mandible fitted to it: a U-shaped arch with two
    rami (a mask fused with the maxilla or holding a piece of skull does not fit);
``completeness``
    the mask's volume against that of the mean mandible fitted to it (thin bone lost, or grown
    into the neighbours);
``symmetry``
    the share of the mask whose mirror image across the fitted mid-sagittal plane is mask too,
    the median over arch sectors (a defect removes a few sectors, not the median);
``condyles``
    each condyle present: mask within ``QUALITY_CONDYLE_MM`` of the fitted condyle top (a
    condyle outside the scan's field of view is noted, not counted);
``position``
    soft tissue under the chin and anterior body in the CT (the floor of the mouth): an arch
    found in the cranium, the maxilla or the shoulders has bone there;
``inferior_border``
    the lower border of the body continuous: every ``QUALITY_ARCH_SECTOR_DEG`` sector of the
    arch has mask along the fitted inferior border (sectors in a given defect region excepted).

Each check has a sub-score in 0..1 (a ramp between a failing and a passing value, stated in
:mod:`tolerances`); the plausibility score is their geometric mean. Below
``segmentation.min_quality``, or with any check below ``QUALITY_CHECK_FLOOR``, the segmentation is
refused with the reasons.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from mandible_scaffold import tolerances as tol
from mandible_scaffold.ct.volume import Volume


def _ramp(value: float, bad: float, good: float) -> float:
    """0 at ``bad``, 1 at ``good`` (either order), linear between."""
    if good == bad:
        return float(value >= good)
    return float(np.clip((value - bad) / (good - bad), 0.0, 1.0))


def _lookup(mask: np.ndarray, vol: Volume, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mask value at LPS points (nearest voxel) and whether each point is inside the volume."""
    ijk = np.rint(vol.world_to_index(xyz)).astype(int)
    inside = np.all((ijk >= 0) & (ijk < np.array(mask.shape)), axis=1)
    v = np.zeros(len(xyz), bool)
    v[inside] = mask[tuple(ijk[inside].T)]
    return v, inside


def _scanned(hu: Volume, xyz: np.ndarray) -> bool:
    """Whether the axial slice through a point holds the patient (not padding outside the scan)."""
    k_axis = int(np.argmax(np.abs(hu.direction[2])))
    ijk = hu.world_to_index(np.asarray(xyz, float)[None])[0]
    k = int(np.clip(np.rint(ijk[k_axis]), 0, hu.shape[k_axis] - 1))
    idx = [slice(None, None, 4)] * 3
    idx[k_axis] = k
    sl = hu.data[tuple(idx)]
    return bool(np.count_nonzero(sl > tol.BODY_MIN_HU) >= tol.BODY_MIN_SLICE_FRACTION * sl.size)


def _arch_angle(q: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Angle (deg) of template-frame points about the arch centre: 0 at the chin, + to the left."""
    return np.degrees(np.arctan2(q[:, 0] - centre[0], -(q[:, 1] - centre[1])))


def quality_account(mask: Volume, frame=None, exclude: np.ndarray | None = None, min_quality: float = 0.5,
                    fit=None, template=None, init=None, hu: Volume | None = None) -> dict:
    """Plausibility of a mandible mask.

    Parameters
    ----------
    mask : Volume
        Boolean mandible mask (LPS affine).
    frame : (origin, R) or None
        Mid-sagittal frame of the head (rows of ``R``: left, posterior, superior), for the fit.
    exclude : (ni, nj, nk) bool or None
        Voxels of a planned or existing defect: not held against the inferior border.
    min_quality : float
        Threshold of ``passed``.
    fit : shape_prior.Fit or None
        The mean mandible already fitted to the mask (default: fitted here).
    hu : Volume or None
        The CT the mask came from: the soft tissue under the chin is checked in it (``position``).
    init : shape_prior.Fit or None
        A fit to the scan to start the fit to the mask from (skips the global search).

    Returns
    -------
    dict
        ``score`` (0..1), ``threshold``, ``passed``, ``reasons`` (one per check: ``check``,
        ``value``, ``score``, ``ok``, ``message``), ``fit`` (the pose).

    One helper per check, in the order of the reasons: :func:`_volume_reason`,
    :func:`_fit_reasons` (shape, completeness), :func:`_symmetry_reason`,
    :func:`_condyle_reason`, :func:`_border_reason`, with a CT :func:`_scan_reasons`
    (bone_coverage, position); :func:`_verdict` combines them.
    """
    from mandible_scaffold.segmentation.shape_prior import fit_template, load_template, prior_on_grid, template_landmarks

    t = template or load_template()
    m = np.asarray(mask.data, bool)
    reasons = [_volume_reason(m, mask)]
    if not m.any():
        return {"score": 0.0, "threshold": min_quality, "passed": False, "reasons": reasons, "fit": None}

    if fit is None:
        fit = fit_template(mask, t, frame, bone=m.astype(np.float32), init=init, candidates=1)
    P = prior_on_grid(fit, mask, t)
    keep = np.ones(m.shape, bool) if exclude is None else ~np.asarray(exclude, bool)
    reasons += _fit_reasons(m, P >= 0.5, keep)
    lm = template_landmarks(t)
    near = ndi.binary_dilation(m, iterations=1)
    q = _template_frame_points(m, mask, fit)
    reasons.append(_symmetry_reason(q, near, mask, fit, lm, exclude))
    reasons.append(_condyle_reason(m, mask, fit, lm, q, exclude, hu))
    reasons.append(_border_reason(t.points(0.5), near, mask, fit, lm, exclude))
    if hu is not None:
        reasons += _scan_reasons(m, mask, P, keep, hu, fit, t)
    return _verdict(reasons, min_quality, fit)


def _reason(check: str, value, score: float, message: str) -> dict:
    """One check's entry of ``reasons`` (``ok``: a sub-score of at least 0.5)."""
    return {"check": check, "value": value, "score": round(float(score), 3), "ok": bool(score >= 0.5),
            "message": message}


def _volume_reason(m: np.ndarray, mask: Volume) -> dict:
    """``volume``: the mask's volume against the adult range."""
    vol_cm3 = float(np.count_nonzero(m)) * mask.voxel_volume / 1000.0
    lo, hi = tol.QUALITY_VOLUME_CM3
    s_vol = min(_ramp(vol_cm3, 0.5 * lo, lo), _ramp(vol_cm3, 1.5 * hi, hi))
    return _reason("volume", round(vol_cm3, 1), s_vol,
                   f"volume {vol_cm3:.1f} cm^3 ({'within' if s_vol >= 1 else 'outside'} the adult range "
                   f"{lo:g}..{hi:g} cm^3)")


def _fit_reasons(m: np.ndarray, core: np.ndarray, keep: np.ndarray) -> list[dict]:
    """``shape`` (Dice of the mask with the fitted mean mandible's ``core``) and ``completeness``
    (their volume ratio), both outside the defect (``keep``: voxels counted, grid shape)."""
    dice = 2.0 * np.count_nonzero(core & m & keep) / max(np.count_nonzero(core & keep) + np.count_nonzero(m & keep), 1)
    bad, good = tol.QUALITY_SHAPE_DICE
    s_shape = _ramp(dice, bad, good)
    shape = _reason("shape", round(float(dice), 3), s_shape,
                    f"agreement with the mean mandible fitted to the mask: Dice {dice:.2f} (arch with rami; "
                    f"below {good:g} it is {'not ' if s_shape < 0.5 else ''}mandible-like)")

    # completeness: the mask against the mean mandible fitted to it (same size and pose); a
    # mask of the cortex alone (thin bone lost to partial volume) or one grown into neighbours
    # is far from 1
    ratio = np.count_nonzero(m & keep) / max(np.count_nonzero(core & keep), 1)
    lo_r, hi_r = tol.QUALITY_FILL_RATIO
    s_fill = min(_ramp(ratio, lo_r[0], lo_r[1]), _ramp(ratio, hi_r[1], hi_r[0]))
    fill = _reason("completeness", round(float(ratio), 3), s_fill,
                   f"mask volume {ratio:.2f} x that of the mean mandible fitted to it"
                   + ("" if s_fill >= 0.5 else (" (bone lost: thin cortex at coarse voxels? check the HU window)"
                                                if ratio < 1 else " (grown into neighbouring bone?)")))
    return [shape, fill]


def _template_frame_points(m: np.ndarray, mask: Volume, fit) -> np.ndarray:
    """Mask voxel centres (at most 30000, a fixed random sample) in the template frame (N, 3) mm."""
    idx = np.argwhere(m)
    rng = np.random.default_rng(0)
    if len(idx) > 30000:
        idx = idx[rng.choice(len(idx), 30000, replace=False)]
    xyz = mask.index_to_world(idx.astype(float))
    return (xyz - fit.t) @ np.linalg.inv(fit.A).T


def _symmetry_reason(q: np.ndarray, near: np.ndarray, mask: Volume, fit, lm: dict,
                     exclude: np.ndarray | None = None) -> dict:
    """``symmetry``: the median over arch sectors of the share of the mask points ``q`` (template
    frame) whose mirror image lies on the mask (``near``: the mask grown by a voxel) or in the
    defect region ``exclude`` (its partner was resected: a hemimandible's whole healthy side
    mirrors into it)."""
    flip = np.diag([-1.0, 1.0, 1.0])
    mirrored = (q @ flip) @ fit.A.T + fit.t
    hit, inside = _lookup(near, mask, mirrored)
    if exclude is not None:
        hit |= _lookup(np.asarray(exclude, bool), mask, mirrored)[0]
    ang = _arch_angle(q, lm["arch_centre"])
    sec = tol.QUALITY_ARCH_SECTOR_DEG
    bins = np.floor(ang / sec).astype(int)
    fr = [float(hit[(bins == b) & inside].mean()) for b in np.unique(bins)
          if np.count_nonzero((bins == b) & inside) >= 20]
    sym = float(np.median(fr)) if fr else 0.0
    bad, good = tol.QUALITY_SYMMETRY
    s_sym = _ramp(sym, bad, good)
    return _reason("symmetry", round(sym, 3), s_sym,
                   f"left/right symmetry {sym:.2f} (median share of the mask mirrored onto mask, by arch sector)")


def _condyle_reason(m: np.ndarray, mask: Volume, fit, lm: dict, q: np.ndarray, exclude: np.ndarray | None,
                    hu: Volume | None) -> dict:
    """``condyles``: mask near each fitted condyle top, or the ramus of that side reaching its
    height; a condyle outside the field of view or in the defect region is noted, not counted."""
    shape = np.array(mask.shape)
    cond_scores, cond_msgs = [], []
    for side in ("left", "right"):
        c = lm[f"condyle_{side}"] @ fit.A.T + fit.t
        cijk = mask.world_to_index(c[None])[0]
        if np.any(cijk < -0.5) or np.any(cijk > shape - 0.5) or (hu is not None and not _scanned(hu, c)):
            cond_msgs.append(f"{side} condyle outside the field of view")
            continue
        if exclude is not None and _lookup(np.asarray(exclude, bool), mask, c[None])[0][0]:
            cond_msgs.append(f"{side} condyle in the defect region")
            continue
        r = tol.QUALITY_CONDYLE_MM
        pad = np.ceil(r / mask.spacing).astype(int)
        ci = np.rint(cijk).astype(int)
        win = tuple(slice(max(a - p, 0), b + p + 1) for a, b, p in zip(ci, ci, pad))
        sub = np.argwhere(m[win])
        if len(sub):
            d = np.linalg.norm(mask.index_to_world((sub + [w.start for w in win]).astype(float)) - c, axis=1).min()
        else:
            d = np.inf
        ok = d <= r
        if not ok:
            # the fitted condyle may sit off a condyle of another shape: the ramus of that side
            # reaching the condyle's height counts as well
            sgn = 1.0 if side == "left" else -1.0
            qs = q[(q[:, 0] * sgn > 15.0) & (q[:, 1] > lm["arch_centre"][1] - 10.0)]
            top = float(qs[:, 2].max()) if len(qs) else -np.inf
            ok = top >= lm[f"condyle_{side}"][2] - r
        cond_scores.append(1.0 if ok else 0.0)
        cond_msgs.append(f"{side} condyle {'present' if ok else 'missing'}"
                         + (f" ({d:.1f} mm from the expected top)" if np.isfinite(d) else ""))
    s_cond = float(np.mean(cond_scores)) if cond_scores else 1.0
    return _reason("condyles", len(cond_scores) and int(sum(cond_scores)), max(s_cond, 0.0) if cond_scores else 1.0,
                   "; ".join(cond_msgs))


def _border_reason(tp: np.ndarray, near: np.ndarray, mask: Volume, fit, lm: dict,
                   exclude: np.ndarray | None) -> dict:
    """``inferior_border``: sector by sector along the body, the mask (``near``) along the lowest
    band of the template's points ``tp`` (N, 3) template mm; sectors outside the scan or in the
    defect region are not checked."""
    sec = tol.QUALITY_ARCH_SECTOR_DEG
    tang = _arch_angle(tp, lm["arch_centre"])
    body = np.abs(tang) <= tol.QUALITY_BODY_HALF_ANGLE_DEG
    tb = np.floor(tang / sec).astype(int)
    gaps, checked = [], 0
    for b in np.unique(tb[body]):
        sel = body & (tb == b)
        zmin = tp[sel, 2].min()
        low = tp[sel & (tp[:, 2] <= zmin + tol.QUALITY_BORDER_BAND_MM)]
        pts = low @ fit.A.T + fit.t
        v, ins = _lookup(near, mask, pts)
        if ins.mean() < 0.5:
            continue
        if exclude is not None:
            ex, _ = _lookup(exclude, mask, pts)
            if ex.mean() > 0.2:
                continue
        checked += 1
        cov = float(v[ins].mean())
        if cov < tol.QUALITY_BORDER_MIN_COVER:
            gaps.append((int(b * sec), round(cov, 2)))
    s_border = 1.0 if not gaps else max(0.0, 1.0 - 0.5 * len(gaps))
    return _reason("inferior_border", len(gaps), s_border,
                   "inferior border continuous" if not gaps else
                   f"inferior border interrupted in {len(gaps)} of {checked} arch sectors of {sec:g} deg "
                   f"(at {', '.join(f'{a:+d} deg: {c:.0%} covered' for a, c in gaps[:4])}; 0 = chin, + = left)")


def _scan_reasons(m: np.ndarray, mask: Volume, P: np.ndarray, keep: np.ndarray, hu: Volume, fit, t) -> list[dict]:
    """With the CT: ``bone_coverage`` (the scan's bone inside the deep core of the fitted mean
    mandible, ``P`` its probability on the mask's grid, that the mask holds) and ``position``
    (soft tissue under the chin)."""
    from mandible_scaffold.segmentation.bone_window import adapted_hu_min
    from mandible_scaffold.segmentation.shape_prior import context_below

    # coverage: the scan's bone (window adapted to its voxels) inside the deep core of the
    # fitted mean mandible that the mask holds; a mask of the cortex alone (the paper's
    # window on coarse voxels) or one missing a piece leaves much of it out
    lo_hu, _ = adapted_hu_min(hu.data, hu.spacing, tol.BONE_HU_MIN)
    deep = np.argwhere((P >= tol.QUALITY_CORE_P) & keep)
    if len(deep):
        xyz_d = mask.index_to_world(deep.astype(float))
        hu_ijk = np.rint(hu.world_to_index(xyz_d)).astype(int)
        ok_i = np.all((hu_ijk >= 0) & (hu_ijk < np.array(hu.shape)), axis=1)
        vals = np.full(len(deep), -1000.0)
        vals[ok_i] = hu.data[tuple(hu_ijk[ok_i].T)]
        is_bone = vals >= lo_hu
        cov = float(m[tuple(deep[is_bone].T)].mean()) if is_bone.any() else 1.0
    else:
        cov = 0.0
    bad, good = tol.QUALITY_BONE_COVERAGE
    s_cov = _ramp(cov, bad, good)
    coverage = _reason("bone_coverage", round(cov, 3), s_cov,
                       f"the mask holds {cov:.0%} of the scan's bone (above {lo_hu:.0f} HU) inside the fitted mean "
                       f"mandible" + ("" if s_cov >= 0.5 else " (bone left out: thin cortex only, or a piece missing)"))

    below = context_below(hu.data, hu, fit, t, is_hu=True)
    bad, good = tol.QUALITY_BONE_BELOW
    s_pos = _ramp(below, bad, good)
    position = _reason("position", round(below, 3), s_pos,
                       f"bone-ness {below:.2f} under the chin (soft tissue expected; an arch fitted into the "
                       f"cranium, maxilla or shoulders has bone there)")
    return [coverage, position]


def _verdict(reasons: list[dict], min_quality: float, fit) -> dict:
    """The account: the geometric mean of the sub-scores against ``min_quality``, and the floor."""
    scores = np.array([max(r["score"], 0.01) for r in reasons])
    score = float(np.exp(np.mean(np.log(scores))))
    # one check failing outright (a mask in the wrong place, a condyle missing) is enough
    floor_ok = bool(scores.min() >= tol.QUALITY_CHECK_FLOOR) or min_quality <= 0.0  # 0 accepts all
    return {"score": round(score, 3), "threshold": min_quality, "check_floor": tol.QUALITY_CHECK_FLOOR,
            "passed": bool(score >= min_quality and floor_ok),
            "reasons": reasons, "fit": {**{k: v for k, v in fit.params.items() if not k.startswith("_")},
                                              "fit_score": round(fit.score, 4)}}


def failed_reasons(quality: dict) -> list[str]:
    return [r["message"] for r in quality.get("reasons", []) if not r["ok"]]


def defect_exclusion(vol: Volume, defect, margin_mm: float = tol.QUALITY_DEFECT_MARGIN_MM) -> np.ndarray | None:
    """Voxels of ``vol`` in a case's defect region (``DefectSettings`` or its dict), grown by a margin.

    Two planes: the slab between them (on the side of each plane where the other plane's point
    lies). One plane with ``side``: the half-space beyond the cut towards that half's far end
    (``tol.DEFECT_ONE_STUMP_FAR_END_LPS``: the rebuilt ramus, angle or half); without a side, the
    half-space away from the bone's centroid (a mask). A box: the box. ``None`` without a region.
    """
    if defect is None:
        return None
    d = defect if isinstance(defect, dict) else defect.model_dump()
    idx = [np.arange(n, dtype=np.float32).reshape([-1 if a == b else 1 for b in range(3)])
           for a, n in enumerate(vol.shape)]

    def along(direction, point) -> np.ndarray:
        """(x - point) . direction for every voxel centre x, by the affine (no (N, 3) array)."""
        g = np.asarray(direction, float) @ vol.affine[:3, :3]
        off = float(np.asarray(direction, float) @ (vol.affine[:3, 3] - np.asarray(point, float)))
        return (idx[0] * np.float32(g[0]) + idx[1] * np.float32(g[1]) + idx[2] * np.float32(g[2])
                + np.float32(off))

    if d.get("box"):
        lo = np.asarray(d["box"]["min_mm"], float) - margin_mm
        hi = np.asarray(d["box"]["max_mm"], float) + margin_mm
        out = np.ones(vol.shape, bool)
        for a in range(3):
            e = np.eye(3)[a]
            out &= (along(e, lo) >= 0) & (along(e, hi) <= 0)
        return out
    planes = d.get("planes") or []
    if not planes:
        return None
    pts = [np.asarray(p["point"], float) for p in planes]
    nrm = [np.asarray(p["normal"], float) / np.linalg.norm(p["normal"]) for p in planes]
    if len(planes) == 2:
        inside = np.ones(vol.shape, bool)
        for i, j in ((0, 1), (1, 0)):
            sgn = np.sign((pts[j] - pts[i]) @ nrm[i]) or 1.0
            inside &= along(nrm[i] * sgn, pts[i]) >= -margin_mm
        return inside
    if d.get("side") in ("left", "right"):
        # one stump: the defect is the far end of that half (its condyle lies lateral, behind and
        # above any cut of body, angle or ramus). The bone's centroid cannot tell: in a CT every voxel
        # is non-zero and the head's centre lies behind a body cut, on the defect's side.
        far = np.asarray(tol.DEFECT_ONE_STUMP_FAR_END_LPS, float) * [1.0 if d["side"] == "left" else -1.0, 1.0, 1.0]
        sgn = np.sign(far @ nrm[0]) or 1.0
        return along(nrm[0] * sgn, pts[0]) >= -margin_mm
    m = np.asarray(vol.data, bool)
    centroid = vol.index_to_world(np.argwhere(m).mean(axis=0)[None])[0] if m.any() else pts[0]
    sgn = -(np.sign((centroid - pts[0]) @ nrm[0]) or 1.0)
    return along(nrm[0] * sgn, pts[0]) >= -margin_mm
