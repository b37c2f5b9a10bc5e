"""Mid-sagittal plane sources for a one-stump defect and their combination (issue #28, item 1a).

With half the mandible gone the plane fitted by symmetry (:func:`repair.symmetry.find_symmetry_plane`)
rests on the short arch in front of the cut, and its turn about the vertical is weakly fixed. A
half-mandible's own shape (the ramus's direction, the body's curvature, the gonial angle) says where
the midline is, which the symmetry of the bone left cannot: :func:`shape_model_plane` fits the
statistical shape model (:mod:`repair.shape_model`) to the bone left and reads the plane off the
fitted instance. :func:`combine_planes` joins planes from several sources by their stated spreads and
reports how far they disagree.

Planes are dicts with ``point`` (3,) and ``normal`` (3, unit, +x: to the patient's left), LPS mm.
A candidate (an input of :func:`combine_planes`) is ``{"source": str, "point", "normal",
"sigma_deg": float, "sigma_mm": float}`` (the source's spread: the angle of its normal and its offset
at the reference point, one standard deviation, as measured against the intact mandible's plane),
with anything else kept in the report.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np
import trimesh

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import InputError, QAError
from mandible_scaffold.repair.defect import unit
from mandible_scaffold.repair.symmetry import plane_dict, reflection_matrix


def _plus_x(n) -> np.ndarray:
    n = unit(n)
    return n if n[0] >= 0 else -n


# --------------------------------------------------------------------------- shape-model plane


def fit_to_bone(model, original: trimesh.Trimesh, excluded: Callable[[np.ndarray], np.ndarray],
                init_plane: Optional[dict] = None, seed: int = 0) -> tuple[np.ndarray, dict]:
    """The shape model fitted to the bone left (:func:`repair.shape_model.fit_model`): surface
    samples of ``original`` (``tol.SHAPE_MODEL_FIT_POINTS``) outside ``excluded`` (the defect region
    and its margin, so no cut face), the instance's vertices there left out of the pairs.

    ``init_plane``: start with the model's mid-sagittal plane on this plane (its normal turned onto
    the plane's by the smallest rotation, the model's centre on the target's centroid projected onto
    the plane, scale 1): with half the mandible gone the default start (centroids and sizes matched)
    puts the model's centre 15-25 mm to the side of the midline and shrinks it. Returns (vertices
    (p, 3) LPS mm, fit info)."""
    from mandible_scaffold.repair import shape_model as sm

    pts, _ = trimesh.sample.sample_surface(original, tol.SHAPE_MODEL_FIT_POINTS, seed=seed)
    pts = np.asarray(pts)[~excluded(np.asarray(pts))]
    init = None
    if init_plane is not None:
        n = _plus_x(init_plane["normal"])
        # the model frame has LPS axes; its mean's plane is within 1.5 deg of x = 0
        R = _rotation_onto(np.array([1.0, 0.0, 0.0]), n)
        q = np.asarray(init_plane["point"], float)
        c = pts.mean(axis=0)
        init = np.eye(4)
        init[:3, :3] = R
        init[:3, 3] = c - ((c - q) @ n) * n - R @ model.mean.mean(axis=0)
    return sm.fit_model(model, pts, excluded=excluded, init=init)


def _rotation_onto(a, b) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``a`` onto ``b`` (Rodrigues)."""
    a, b = unit(a), unit(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _start_planes(init_plane: Optional[dict], turns_deg: Sequence[float]) -> list:
    """The fit's starts: the default (None), and ``init_plane`` turned about the vertical by each of
    ``turns_deg`` (0 included: the plane itself)."""
    starts: list = [None]
    if init_plane is None:
        return starts
    n = _plus_x(init_plane["normal"])
    for deg in turns_deg:
        a = np.radians(deg)
        Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        starts.append({"point": init_plane["point"], "normal": (Rz @ n).tolist()})
    return starts


def shape_model_plane(original: trimesh.Trimesh, region, init_plane: Optional[dict] = None, model=None,
                      seed: int = 0, turns_deg: Sequence[float] = tol.PLANE_SHAPE_MODEL_START_TURNS_DEG) -> dict:
    """The mid-sagittal plane of the shape model fitted to the bone left of a one-stump defect.

    ``region``: the defect region (:class:`repair.defect.DefectRegion`), left out with
    ``tol.SHAPE_MODEL_FIT_MARGIN_MM``. The fit (:func:`fit_to_bone`) is started from the model's
    default placement and from ``init_plane`` (the arch-left plane) turned about the vertical by
    each of ``turns_deg``; the start whose fit meets the bone closest (lowest RMS of the trimmed
    pairs) is kept: with half the mandible gone a single start ends in a local minimum turned
    2-10 deg on some masks, with a higher RMS.

    The plane is the fitted instance's own symmetry plane
    (:func:`repair.symmetry.find_symmetry_plane` on its whole surface, the predicted missing half
    included): the model's shape knowledge (where a half with this ramus, body and angle puts its
    midline) enters through the half it predicts. Why not the midpoints of the model's
    mirror-paired vertices (:func:`repair.shape_model.mirror_pairing`): on the 2.8 mm vertex grid
    the nearest-vertex pairing is up to half a spacing off in a way that does not cancel; on an
    instance fitted to a whole intact mandible (0522c0014) that plane was 3.2 deg off the
    mandible's own, the instance's symmetry plane 0.6 deg. (The model frame's x = 0 carried by the
    fitted similarity would leave out the asymmetric modes the fit found.)
    Returns a candidate dict (source ``shape_model``) with ``instance`` (p, 3) and ``fit`` (with
    ``starts``: each start's RMS)."""
    from mandible_scaffold.repair import shape_model as sm
    from mandible_scaffold.repair.symmetry import find_symmetry_plane

    model = model or sm.load_model()
    margin = tol.SHAPE_MODEL_FIT_MARGIN_MM
    excl = lambda x: region.contains(x, margin=margin)  # noqa: E731
    fits = [fit_to_bone(model, original, excl, st, seed) for st in _start_planes(init_plane, turns_deg)]
    X, info = min(fits, key=lambda f: f[1]["rms_mm"])
    inst = trimesh.Trimesh(X, model.faces, process=False)
    sym = find_symmetry_plane(inst)
    return {"source": "shape_model", "point": sym["point"], "normal": sym["normal"], "instance": X,
            "fit": {**info, "instance_symmetry_rms_mm": sym["rms_mm"],
                    "starts_rms_mm": [f[1]["rms_mm"] for f in fits]}}


# --------------------------------------------------------------------------- combination


def plane_offset(point, normal, at) -> float:
    """Signed distance (mm) from ``at`` (3,) to the plane (point, normal), along the normal."""
    return float((np.asarray(at, float) - np.asarray(point, float)) @ _plus_x(normal))


def placement_between(a: dict, b: dict, points: np.ndarray) -> Optional[float]:
    """Mean distance (mm) between where the reflections across planes ``a`` and ``b`` put ``points``
    (n, 3): how far apart the two sources would place the rebuilt bone; None without points."""
    if points is None or len(points) == 0:
        return None
    Sa = reflection_matrix(a["point"], _plus_x(a["normal"]))
    Sb = reflection_matrix(b["point"], _plus_x(b["normal"]))
    pa = points @ Sa[:3, :3].T + Sa[:3, 3]
    pb = points @ Sb[:3, :3].T + Sb[:3, 3]
    return float(np.mean(np.linalg.norm(pa - pb, axis=1)))


def combine_planes(candidates: Sequence[dict], at=None, points: Optional[np.ndarray] = None,
                   bound_sigmas: float = tol.PLANE_DISAGREEMENT_SIGMAS) -> dict:
    """One plane from several sources, weighted by their spreads, and how far they agree.

    ``candidates``: dicts ``{source, point, normal, sigma_deg, sigma_mm}`` (see the module). The
    normal is the mean of the sources' normals weighted by ``1 / sigma_deg²``; the plane passes at
    distance ``sum(w_i d_i)`` from the reference point ``at`` (default: the mean of the sources'
    points), ``d_i`` each source's offset there and ``w_i`` proportional to ``1 / sigma_mm²`` (both
    the inverse-variance mean, the maximum-likelihood plane of independent Gaussian sources).

    Agreement, of every pair of sources: the angle between their normals (deg), the distance
    between the planes at ``at`` (mm) and, with ``points`` (the bone to be mirrored, (n, 3)), the
    mean distance between where the two reflections put it (:func:`placement_between`). A pair
    ``disagrees`` when the angle exceeds ``bound_sigmas`` times the root sum of squares of their
    ``sigma_deg`` or the offset ``bound_sigmas`` times that of their ``sigma_mm``.

    Returns a plane dict (:func:`repair.symmetry.plane_dict`: the pure reflection across the
    combined plane) with ``sources`` (each candidate's plane, sigma and weights), ``agreement`` (per
    pair) and ``disagrees`` (bool)."""
    cands = [dict(c) for c in candidates]
    if not cands:
        raise InputError("combine_planes: no plane sources given")
    for c in cands:
        for k in ("point", "normal", "sigma_deg", "sigma_mm"):
            if c.get(k) is None:
                raise InputError(f"combine_planes: source {c.get('source', '?')!r} has no {k}")
        if not (c["sigma_deg"] > 0 and c["sigma_mm"] > 0):
            raise InputError(f"combine_planes: source {c['source']!r} has a spread that is not positive")
    normals = np.array([_plus_x(c["normal"]) for c in cands])
    wn = np.array([1.0 / c["sigma_deg"] ** 2 for c in cands])
    wd = np.array([1.0 / c["sigma_mm"] ** 2 for c in cands])
    wn, wd = wn / wn.sum(), wd / wd.sum()
    n = _plus_x(wn @ normals)
    at = np.mean([np.asarray(c["point"], float) for c in cands], axis=0) if at is None else np.asarray(at, float)
    # each source's plane crosses the line through ``at`` along the combined normal at ``at - d_i n``
    d = np.array([((at - np.asarray(c["point"], float)) @ m) / max(float(m @ n), 1e-6)
                  for c, m in zip(cands, normals)])
    point = at - float(wd @ d) * n
    pairs = []
    for i in range(len(cands)):
        for j in range(i + 1, len(cands)):
            a, b = cands[i], cands[j]
            ang = float(np.degrees(np.arccos(np.clip(normals[i] @ normals[j], -1.0, 1.0))))
            off = float(abs(d[i] - d[j]))
            lim_deg = bound_sigmas * float(np.hypot(a["sigma_deg"], b["sigma_deg"]))
            lim_mm = bound_sigmas * float(np.hypot(a["sigma_mm"], b["sigma_mm"]))
            pairs.append({"sources": [a["source"], b["source"]], "angle_deg": ang, "offset_mm": off,
                          "placement_mm": placement_between(a, b, points), "bound_deg": lim_deg, "bound_mm": lim_mm,
                          "disagrees": bool(ang > lim_deg or off > lim_mm)})
    src = [{"source": c["source"], "point": list(map(float, c["point"])), "normal": _plus_x(c["normal"]).tolist(),
            "sigma_deg": float(c["sigma_deg"]), "sigma_mm": float(c["sigma_mm"]), "weight_normal": float(w1),
            "weight_offset": float(w2), **{k: v for k, v in c.items() if k in ("method", "fit", "inlier_fraction",
                                                                                "rms_mm", "note")}}
           for c, w1, w2 in zip(cands, wn, wd)]
    out = plane_dict(point, n, sources=src, agreement=pairs, disagrees=any(p["disagrees"] for p in pairs),
                     reference_point=at.tolist(), bound_sigmas=bound_sigmas)
    out["method"] = "combined: " + " + ".join(c["source"] for c in cands) + " (inverse-variance weights)"
    return out


def disagreement_warning(combined: dict) -> Optional[dict]:
    """The serious warning ``repair_plane_sources_disagree`` naming the sources that disagree beyond
    the bound, with the angle, offset and placement between them; None when they agree."""
    from mandible_scaffold.checks import warning

    bad = [p for p in combined.get("agreement", []) if p["disagrees"]]
    if not bad:
        return None
    parts = []
    for p in bad:
        place = f", the rebuilt bone placed {p['placement_mm']:.1f} mm apart" if p.get("placement_mm") is not None else ""
        parts.append(f"{p['sources'][0]} and {p['sources'][1]} differ by {p['angle_deg']:.1f} deg and "
                     f"{p['offset_mm']:.1f} mm{place} (bound {p['bound_deg']:.1f} deg / {p['bound_mm']:.1f} mm: "
                     f"{combined['bound_sigmas']:g} times their combined spread)")
    return warning(
        "repair_plane_sources_disagree",
        "the mid-sagittal plane's sources disagree: " + "; ".join(parts) + ". At least one is wrong here (an "
        "asymmetric jaw, a bone left too short for the shape model, a wrong defect side): the combined plane lies "
        "between them and the rebuilt half may be off by the placement above. Look at plane.json -> sources and "
        "at the repair against the joint, or give repair.plane (e.g. midline landmarks of the skull).",
        serious=True)


def one_stump_plane(original: trimesh.Trimesh, region, arch_plane: dict, settings) -> dict:
    """The plane of a one-stump repair from the arch left (``arch_plane``, the symmetry fit) and the
    shape model, as ``settings`` (``config.PlaneSourceSettings``) asks for this defect's ``kind``
    (``half``: the cut in the body, ``ramus``: the cut above the angle, by :func:`stump_kind`).

    Returns the plane dict to mirror with: the arch plane alone (with ``sources`` saying why) where
    the shape model is not used, else :func:`combine_planes` of the two with the arch plane's
    jackknife kept (its spread then overstates the combined plane's) and, when they disagree, the
    warning :func:`disagreement_warning` in ``warnings``."""
    kind = stump_kind(region, arch_plane)
    use = settings.shape_model == "on" or (settings.shape_model == "auto" and kind in tol.PLANE_SHAPE_MODEL_KINDS)
    sig = tol.PLANE_SOURCE_SIGMA[kind]
    arch = {"source": "arch", "point": arch_plane["point"], "normal": arch_plane["normal"],
            "sigma_deg": arch_sigma_deg(arch_plane, kind), "sigma_mm": sig["arch"][1],
            "method": arch_plane.get("method"), "inlier_fraction": arch_plane.get("inlier_fraction"),
            "rms_mm": arch_plane.get("rms_mm")}
    if not use:
        out = dict(arch_plane)
        out["sources"] = [{**arch, "weight_normal": 1.0, "weight_offset": 1.0,
                           "note": f"shape model not used (repair.plane_sources.shape_model = {settings.shape_model}, "
                                   f"stump kind {kind})"}]
        out["stump_kind"] = kind
        return out
    try:
        sm_plane = shape_model_plane(original, region, init_plane=arch_plane, seed=settings.seed)
    except (QAError, InputError) as exc:
        from mandible_scaffold.checks import warning

        out = dict(arch_plane)
        out["sources"] = [{**arch, "weight_normal": 1.0, "weight_offset": 1.0,
                           "note": f"shape model failed: {exc}"}]
        out["stump_kind"] = kind
        # the user asked for (or the defect kind calls for) a second opinion on the plane and got none
        out["warnings"] = list(out.get("warnings") or []) + [warning(
            "repair_plane_shape_model_failed",
            f"the shape model could not be fitted to the bone left ({exc}); the mid-sagittal plane is the "
            f"arch's alone (stump kind {kind}), whose turn a one-stump cut fixes weakly. Check the rebuilt "
            "half against the joint, or give repair.plane.", serious=False)]
        return out
    sm_c = {**{k: v for k, v in sm_plane.items() if k != "instance"}, "sigma_deg": sig["shape_model"][0],
            "sigma_mm": sig["shape_model"][1], "method": "shape model fitted to the bone left, the symmetry "
                                                         "plane of the fitted instance"}
    sm_c["fit"] = {k: v for k, v in sm_plane["fit"].items() if k != "weights_sd"}
    pts = _mirrored_bone(original, region, arch_plane)
    comb = combine_planes([arch, sm_c], at=arch_plane["point"], points=pts)
    out = dict(arch_plane)
    for k in ("point", "normal", "transform", "method", "sources", "agreement", "disagrees", "reference_point",
              "bound_sigmas"):
        out[k] = comb[k]
    out["stump_kind"] = kind
    out["arch_plane"] = {"point": arch_plane["point"], "normal": arch_plane["normal"],
                         "transform": arch_plane["transform"]}
    w = disagreement_warning(comb)
    if w:
        out["warnings"] = list(out.get("warnings") or []) + [w]
    return out


def arch_sigma_deg(arch_plane: dict, kind: str) -> float:
    """The arch plane's angular spread (deg) for :func:`combine_planes`: for the kinds in
    ``tol.PLANE_ARCH_SIGMA_ADAPTIVE`` ``hypot(s0, k * jackknife_deg)`` from its own jackknife (a plane
    the arch left fixes firmly weighs more), else (or without a jackknife) the measured RMS of
    ``tol.PLANE_SOURCE_SIGMA``."""
    jk = arch_plane.get("jackknife_deg")
    if kind in tol.PLANE_ARCH_SIGMA_ADAPTIVE and jk is not None and np.isfinite(jk):
        s0, k = tol.PLANE_ARCH_SIGMA_ADAPTIVE[kind]
        return float(np.hypot(s0, k * jk))
    return float(tol.PLANE_SOURCE_SIGMA[kind]["arch"][0])


def _mirrored_bone(original: trimesh.Trimesh, region, plane: dict, n: int = 4000) -> np.ndarray:
    """Surface points (m, 3) of the bone whose reflection across ``plane`` lands in the region: the
    bone that becomes the rebuilt part."""
    pts, _ = trimesh.sample.sample_surface(original, n, seed=7)
    S = reflection_matrix(plane["point"], _plus_x(plane["normal"]))
    img = np.asarray(pts) @ S[:3, :3].T + S[:3, 3]
    return np.asarray(pts)[region.contains(img)]


def stump_kind(region, plane: dict) -> str:
    """``half`` when the one-stump cut is a body cut (its normal within 45 deg of the horizontal and
    its section in front of the ramus: the cut plane's normal more along the arch than up), else
    ``ramus`` (a horizontal cut above the angle, its normal within 45 deg of the plane's vertical)."""
    (p, nrm), = region.planes()
    n = _plus_x(plane["normal"])
    ap = unit(np.array([0.0, 1.0, 0.0]) - n[1] * n)
    si = np.cross(n, ap)
    return "ramus" if abs(unit(nrm) @ si) > np.cos(np.radians(45.0)) else "half"
