"""With a CT: the skull's glenoid fossae as a source of the mid-sagittal plane (issue #28, item 1b).

With one stump the mandible's own plane is fitted to the arch in front of the cut only, and its turn
about the vertical is weakly fixed: a degree moves the rebuilt condyle by ~3 mm. The temporal bone
keeps both joints when a condyle is gone. So, given the CT (``hu``, LPS) and the bone left:

1. **Skull surface** (:func:`skull_surface`): the iso-surface of the CT at ``iso_hu`` (Gaussian
   smoothed by half a voxel) in a box around the mandible's upper part, without the points within
   ``clearance_mm`` of the mandible's own surface (what is left near the joints is the temporal bone:
   the fossa, the articular eminence, the tympanic plate).
2. **Fossa match** (:func:`match_fossa`): the skull surface within ``template_radius_mm`` of the
   intact side's condyle (:func:`posture.condyle_centre` on the bone left) is reflected by the bone
   left's plane and registered rigidly (trimmed point-to-plane ICP) onto the skull surface of the
   other side. The reflected intact condyle carried by that registration is where the lost condyle
   sat in *its* fossa (``expected_condyle_mm``), as the intact one sits in its own.
3. **Plane** (:func:`fossa_plane`): the plane that reflects the intact condyle onto the expected one
   and keeps the reflection of the bone left (its partnered arch) where its own plane puts it: the
   least-squares plane of those two constraints (the condyle's at ``fossa_sigma_mm``, the arch's at
   its symmetry fit's RMS spread over its length), found as a rotation of the bone left's plane about
   its point near the chin and a shift along its normal; the condyle's sigma is doubled until the
   mirror's bone at the cut moves at most ``SKULL_MAX_CUT_SHIFT_MM`` (:func:`bounded_fossa_plane`),
   so the mirrored half still meets the stump.
4. **Check** (:func:`fossa_check`): after the repair, the rebuilt condyle against the expected one:
   the distance, a warning beyond ``SKULL_MAX_CONDYLE_FOSSA_MM``.

Where a step fails (no skull in the CT's field of view near the joints, too few points, a
registration that moves the fossa too far or fits badly) the candidate is not made and the reason is
reported; the plane stays the bone left's, with the warning ``repair_skull_not_used``. Frame LPS, mm.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import trimesh
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from mandible_scaffold import tolerances as tol
from mandible_scaffold.checks import warning
from mandible_scaffold.repair.defect import unit
from mandible_scaffold.repair.posture import condyle_centre
from mandible_scaffold.repair.symmetry import plane_dict, reflection_matrix, trimmed_icp


def _apply(M, x):
    M = np.asarray(M, float)
    return np.asarray(x, float) @ M[:3, :3].T + M[:3, 3]


def skull_surface(hu, mandible: trimesh.Trimesh, iso_hu: float = tol.SKULL_ISO_HU,
                  clearance_mm: float = tol.SKULL_CLEARANCE_MM, margin_mm: float = tol.SKULL_BOX_MARGIN_MM):
    """Bone surface of the head around the mandible's upper half, without the mandible.

    Parameters
    ----------
    hu : ct.volume.Volume
        The CT, HU, LPS affine.
    mandible : trimesh.Trimesh
        The mandible (the bone left), LPS mm.

    Returns
    -------
    (points (n, 3), normals (n, 3)) LPS mm, or two empty arrays when the CT has no bone there.
    """
    from skimage.measure import marching_cubes

    lo, hi = mandible.bounds
    zmid = 0.5 * (lo[2] + hi[2])
    box_lo = np.array([lo[0] - margin_mm, lo[1] - margin_mm, zmid])
    box_hi = hi + margin_mm
    corners = np.array([[x, y, z] for x in (box_lo[0], box_hi[0]) for y in (box_lo[1], box_hi[1])
                        for z in (box_lo[2], box_hi[2])])
    ijk = hu.world_to_index(corners)
    a = np.clip(np.floor(ijk.min(0)).astype(int) - 1, 0, np.array(hu.shape) - 1)
    b = np.clip(np.ceil(ijk.max(0)).astype(int) + 2, 1, np.array(hu.shape))
    empty = (np.zeros((0, 3)), np.zeros((0, 3)))
    if np.any(b - a < 3):
        return empty
    sub = np.asarray(hu.data[a[0]:b[0], a[1]:b[1], a[2]:b[2]], np.float32)
    sub = ndi.gaussian_filter(sub, 0.5)
    if not (sub.min() < iso_hu < sub.max()):
        return empty
    v, f, _, _ = marching_cubes(sub, iso_hu)
    mesh = trimesh.Trimesh(hu.index_to_world(v + a), f, process=False)
    pts, nrm = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
    inside = np.all((pts >= box_lo) & (pts <= box_hi), axis=1)
    pts, nrm = pts[inside], nrm[inside]
    if len(pts) == 0:
        return empty
    ref, _ = trimesh.sample.sample_surface(mandible, tol.SKULL_MANDIBLE_SAMPLES, seed=0)
    d, _ = cKDTree(np.vstack([ref, mandible.vertices])).query(pts, workers=1)
    keep = d > clearance_mm
    return pts[keep], nrm[keep]


def match_fossa(points, normals, plane0: dict, intact_condyle, settings) -> dict:
    """The lost condyle's place in its fossa (see the module): a dict with ``ok``, ``reason`` (when
    not), ``expected_condyle_mm`` (3,), ``reflected_condyle_mm`` (the bone left's plane's image of
    the intact condyle), ``shift_mm`` (between the two), ``rms_mm`` (trimmed, after the fit),
    ``rotation_deg`` (of the fit), ``template_points``, ``target_points``."""
    M0 = np.asarray(plane0["transform"], float)
    c = np.asarray(intact_condyle, float)
    c_ref = _apply(M0, c)
    out = {"intact_condyle_mm": c.tolist(), "reflected_condyle_mm": c_ref.tolist(), "ok": False}
    r_t, r_s = settings.template_radius_mm, settings.template_radius_mm + settings.max_shift_mm
    tmpl = np.linalg.norm(points - c, axis=1) < r_t
    tgt = np.linalg.norm(points - c_ref, axis=1) < r_s
    out.update(template_points=int(tmpl.sum()), target_points=int(tgt.sum()))
    if tmpl.sum() < tol.SKULL_MIN_POINTS or tgt.sum() < tol.SKULL_MIN_POINTS:
        out["reason"] = (f"too little skull bone near the joints ({int(tmpl.sum())} points around the intact condyle, "
                         f"{int(tgt.sum())} on the other side; at least {tol.SKULL_MIN_POINTS}): the CT's field of view "
                         "may end below the skull base, or the bone there is thinner than the grid resolves")
        return out
    src = _apply(M0, points[tmpl])
    tp, tn = points[tgt], normals[tgt]
    if settings.fit == "rigid":
        T, res = trimmed_icp(src, cKDTree(tp), tp, tn, trim=tol.SKULL_ICP_TRIM, iters=settings.icp_iterations)
    else:
        T, res = _translation_icp(src, cKDTree(tp), tp, tn, settings.icp_iterations)
    k = max(1, int(tol.SKULL_ICP_TRIM * len(res)))
    rms = float(np.sqrt(np.mean(np.sort(res)[:k] ** 2)))
    f = _apply(T, c_ref)
    rot = float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))
    out.update(expected_condyle_mm=f.tolist(), shift_mm=float(np.linalg.norm(f - c_ref)), rms_mm=rms,
               rotation_deg=rot, fit_transform=T.tolist())
    if out["shift_mm"] > settings.max_shift_mm:
        out["reason"] = (f"the reflected fossa moved {out['shift_mm']:.1f} mm to fit the other side's skull "
                         f"(repair.skull.max_shift_mm = {settings.max_shift_mm:g}): no fossa like the intact one there")
    elif rms > settings.max_rms_mm:
        out["reason"] = (f"the reflected fossa fits the other side's skull with {rms:.1f} mm RMS "
                         f"(repair.skull.max_rms_mm = {settings.max_rms_mm:g})")
    elif rot > tol.SKULL_MAX_ROTATION_DEG:
        out["reason"] = f"the fossa registration turned {rot:.0f} deg (at most {tol.SKULL_MAX_ROTATION_DEG:g})"
    else:
        out["ok"] = True
    return out


def _translation_icp(src, tree, tp, tn, iters: int):
    """Trimmed point-to-plane ICP of ``src`` (n, 3) onto the target, translation only: (T 4x4,
    residuals (n,) mm). A fossa template of ~25 mm turns freely on a coarse grid (4-14 deg in a
    rigid fit) and carries the condyle with the turn; the fossa's place is what is wanted."""
    t = np.zeros(3)
    k = max(3, int(tol.SKULL_ICP_TRIM * len(src)))
    for _ in range(iters):
        d, i = tree.query(src + t, workers=1)
        keep = np.argsort(d)[:k]
        n = tn[i[keep]]
        r = np.einsum("ij,ij->i", n, tp[i[keep]] - src[keep] - t)
        step, *_ = np.linalg.lstsq(n, r, rcond=None)
        t = t + step
        if np.linalg.norm(step) < 1e-3:
            break
    T = np.eye(4)
    T[:3, 3] = t
    d, _ = tree.query(src + t, workers=1)
    return T, d


def _rotation(w):
    """Rotation matrix of the rotation vector ``w`` (3,), radians."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def fossa_plane(plane0: dict, intact_condyle, expected_condyle, arch_points, sigma_condyle_mm: float,
                sigma_arch_mm: float) -> dict:
    """The least-squares plane (point (3,), unit normal (3,), ``condyle_residual_mm``,
    ``arch_shift_mm``) that reflects ``intact_condyle`` onto ``expected_condyle`` and keeps the
    reflections of ``arch_points`` (n, 3: the bone left that has a partner) where ``plane0``'s
    registered reflection puts them; residuals weighted by their sigmas (mm; the arch's as one
    constraint of its mean, so thousands of points correlated by the patient's asymmetry count once
    per direction, not thousands of times)."""
    from scipy.optimize import least_squares

    n0, p0 = unit(plane0["normal"]), np.asarray(plane0["point"], float)
    M0 = np.asarray(plane0["transform"], float)
    c, f = np.asarray(intact_condyle, float), np.asarray(expected_condyle, float)
    X = np.asarray(arch_points, float)
    Y = _apply(M0, X)
    w_arch = 1.0 / (sigma_arch_mm * np.sqrt(len(X)))

    def plane_of(q):
        R = _rotation(np.array([q[0], q[1]]) @ _frame(n0))
        n = R @ n0
        return p0 + q[2] * n, n

    def resid(q):
        p, n = plane_of(q)
        S = reflection_matrix(p, n)
        return np.r_[(_apply(S, c) - f) / sigma_condyle_mm, ((_apply(S, X) - Y) * w_arch).ravel()]

    sol = least_squares(resid, np.zeros(3), method="lm")
    p, n = plane_of(sol.x)
    S = reflection_matrix(p, n)
    return {"point": p, "normal": n if n[0] >= 0 else -n,
            "condyle_residual_mm": float(np.linalg.norm(_apply(S, c) - f)),
            "arch_shift_mm": float(np.sqrt(np.mean(np.sum((_apply(S, X) - Y) ** 2, axis=1))))}


def _frame(n):
    """Two unit vectors (2, 3) spanning the plane normal to ``n``."""
    a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = unit(np.cross(n, a))
    return np.array([u, np.cross(n, u)])


def _cut_shift(plane0: dict, point, normal, cut_point) -> float:
    """How far (mm) the plane (point, normal) moves the mirror's bone at the cut from where ``plane0``
    puts it: the stump's partner on the intact side, reflected by both."""
    partner = _apply(plane0["transform"], cut_point)       # a registered reflection is (almost) its own inverse
    return float(np.linalg.norm(_apply(reflection_matrix(point, normal), partner) - cut_point))


def bounded_fossa_plane(plane0: dict, c, f, arch, sigma_condyle_mm: float, sigma_arch_mm: float,
                        cut_point=None) -> dict:
    """:func:`fossa_plane`, its condyle sigma doubled until the plane moves the mirror's bone at the
    cut (``cut_point``, the stump's section centroid) by at most ``SKULL_MAX_CUT_SHIFT_MM`` from where
    the bone left's plane puts it: beyond, the mirrored half no longer meets the stump (OpenKBP pt_9, a
    fossa 12.8 mm from the reflection: the substitute came apart from the stump). Adds
    ``sigma_condyle_mm`` (used) and ``cut_shift_mm``."""
    sigma = sigma_condyle_mm
    while True:
        fp = fossa_plane(plane0, c, f, arch, sigma, sigma_arch_mm)
        shift = None if cut_point is None else _cut_shift(plane0, fp["point"], fp["normal"], cut_point)
        if shift is None or shift <= tol.SKULL_MAX_CUT_SHIFT_MM or sigma > tol.SKULL_MAX_SIGMA_MM:
            return {**fp, "sigma_condyle_mm": sigma, "cut_shift_mm": shift}
        sigma *= 2.0


def skull_candidate(original: trimesh.Trimesh, hu, plane0: dict, side: str, exclude, settings,
                    cut_point=None) -> dict:
    """The skull's plane candidate for a one-stump repair (see the module).

    Parameters
    ----------
    original : the bone left, LPS mm. hu : the CT (ct.volume.Volume, HU, LPS).
    plane0 : the bone left's plane dict (``find_symmetry_plane``), ``side``: the defect's side.
    exclude : callable (n, 3) -> bool, the defect region with its margin (no partner there).
    settings : config.SkullSettings

    Returns
    -------
    dict: ``used`` (bool), ``reason`` when not, ``fossa`` (:func:`match_fossa`), and when used the
    candidate ``{source: "skull_fossae", point, normal, sigma_deg, sigma_mm}`` under ``candidate``
    with the angle to ``plane0`` and how far it moves the chin's image.
    """
    other = "right" if side == "left" else "left"
    rep: dict = {"used": False, "iso_hu": settings.iso_hu}
    c = condyle_centre(original, plane0, other)
    if c is None:
        rep["reason"] = f"no condyle found on the intact ({other}) side of the bone left"
        return rep
    pts, nrm = skull_surface(hu, original, settings.iso_hu, settings.clearance_mm)
    rep["skull_points"] = int(len(pts))
    fossa = match_fossa(pts, nrm, plane0, c, settings)
    rep["fossa"] = {k: v for k, v in fossa.items() if k != "fit_transform"}
    if not fossa["ok"]:
        rep["reason"] = fossa["reason"]
        return rep
    arch, _ = trimesh.sample.sample_surface(original, tol.SKULL_ARCH_SAMPLES, seed=3)
    if exclude is not None:
        arch = arch[~exclude(arch)]
        arch = arch[~exclude(_apply(plane0["transform"], arch))]   # only bone with a partner
    sigma_arch = max(float(plane0.get("rms_mm") or 1.0), tol.SKULL_ARCH_SIGMA_MIN_MM)
    fp = bounded_fossa_plane(plane0, c, fossa["expected_condyle_mm"], arch, settings.fossa_sigma_mm, sigma_arch,
                             cut_point)
    n0 = unit(plane0["normal"])
    angle = float(np.degrees(np.arccos(min(1.0, abs(float(fp["normal"] @ n0))))))
    reach = float(np.linalg.norm(np.asarray(fossa["expected_condyle_mm"]) - c))
    rep.update(used=True, candidate={
        "source": "skull_fossae", "point": fp["point"].tolist(), "normal": fp["normal"].tolist(),
        # a condyle misplaced by sigma_mm turns the plane by about sigma_mm / (condyle to condyle)
        "sigma_mm": settings.fossa_sigma_mm, "sigma_deg": float(np.degrees(settings.fossa_sigma_mm / max(reach, 1.0))),
        "angle_to_bone_plane_deg": angle, "condyle_residual_mm": fp["condyle_residual_mm"],
        "arch_shift_mm": fp["arch_shift_mm"], "arch_points": int(len(arch)),
        "sigma_condyle_mm": fp["sigma_condyle_mm"], "cut_shift_mm": fp["cut_shift_mm"]})
    return rep


def skull_plane(original: trimesh.Trimesh, hu, plane0: dict, region, settings) -> dict:
    """The plane dict the repair uses with a CT (one stump): the skull candidate's plane when it is
    made, else ``plane0``; either way with ``skull`` (the report of :func:`skull_candidate`) and,
    when not used, the warning ``repair_skull_not_used``."""
    plane = dict(plane0)
    if region.kind != "one_stump":
        plane["skull"] = {"used": False, "reason": "the skull's fossae are used for one-stump defects only"}
        return plane
    # before the plane is known the region has no side: its side plane's normal points into the defect
    side = region.side or ("left" if float(region.side_plane[1][0]) > 0 else "right")
    rep = skull_candidate(original, hu, plane0, side,
                          lambda x: region.contains(x, margin=tol.SKULL_EXCLUDE_MARGIN_MM), settings,
                          cut_point=region.sections[0].centroid if region.sections else None)
    if not rep["used"]:
        plane["skull"] = rep
        plane["warnings"] = list(plane.get("warnings") or []) + [warning(
            "repair_skull_not_used", f"the CT's skull was not used for the mid-sagittal plane: {rep['reason']}. The "
            "plane is the bone left's alone; check the rebuilt condyle against the joint in the CT, or give "
            "repair.plane.", serious=False)]
        return plane
    cand = rep["candidate"]
    out = plane_dict(cand["point"], cand["normal"], method="skull: fossae with the bone left")
    for key in ("rms_mm", "inlier_fraction", "confidence", "jackknife_transforms"):
        if key in plane0:
            out[key] = plane0[key]
    out["skull"] = rep
    out["bone_plane"] = {k: plane0[k] for k in ("point", "normal") if k in plane0}
    out["warnings"] = list(plane0.get("warnings") or [])
    # what the plane came from (the one-stump sources and their agreement) stays on record
    for key, value in plane0.items():
        out.setdefault(key, value)
    return out


def fossa_check(plane: dict, repaired: trimesh.Trimesh, side: str) -> Optional[dict]:
    """The rebuilt condyle against the expected one (found in its fossa), after the repair: the
    record for ``plane["skull"]["fossa_check"]`` with the warning ``repair_condyle_off_fossa``
    beyond ``SKULL_MAX_CONDYLE_FOSSA_MM``; None when the skull was not used."""
    sk = plane.get("skull") or {}
    if not sk.get("used"):
        return None
    rebuilt = condyle_centre(repaired, plane, side)
    f = np.asarray(sk["fossa"]["expected_condyle_mm"], float)
    out = {"expected_condyle_mm": f.tolist(), "bound_mm": tol.SKULL_MAX_CONDYLE_FOSSA_MM, "warnings": []}
    if rebuilt is None:
        out["rebuilt_condyle_mm"], out["distance_mm"] = None, None
        return out
    d = float(np.linalg.norm(rebuilt - f))
    out.update(rebuilt_condyle_mm=rebuilt.tolist(), distance_mm=d)
    if d > tol.SKULL_MAX_CONDYLE_FOSSA_MM:
        out["warnings"].append(warning(
            "repair_condyle_off_fossa", f"the rebuilt condyle lies {d:.1f} mm from where the CT's fossa puts it "
            f"(at most {tol.SKULL_MAX_CONDYLE_FOSSA_MM:g} mm): the plane or the stump fit moved it out of the joint; look "
            "at the rebuilt condyle against the fossa in the CT before printing, or give repair.plane.", serious=False))
    return out
