"""Posture of the repair (issue #28, item 3): how the mid-sagittal plane and a rebuilt condyle sit
in the scanner's frame.

The mirror repair is faithful to the bone left, and so to its posture. After an old resection the
remaining mandible drifts (the muscles of the lost side no longer hold it): the plane fitted to it is
rolled and turned, and the reflected half, with its condyle, lands where the drifted bone puts it,
not in the joint. Nothing in the mirror's own figures (its RMS, its confidence) shows it: the plane
fits the bone left well. What shows it is the plane against the scanner's axes (a head is laid
straight in a CT, give or take a few degrees) and, for a one-stump repair, the rebuilt condyle
against the native one: in a healthy jaw both condyles sit at about the same height.

* ``roll_deg``: the plane's rotation about the scanner's anterior-posterior axis (y, LPS), the angle
  of its normal (to the patient's left, +x) out of the axial plane; + when the normal rises, i.e. the
  plane's top leans to the patient's right.
* ``turn_deg``: its rotation about the superior axis (z), the angle of its normal out of the coronal
  plane; + when the normal points back, i.e. the face turns to the patient's left.
* ``condyle``: the native condyle (the side the bone keeps) and the rebuilt one (the defect side of
  the repair model): each the mean of the vertices within ``POSTURE_CONDYLE_HEAD_MM`` below and
  beside (front to back) that side's most superior-posterior point, found among the vertices over
  ``POSTURE_CONDYLE_LATERAL_MM`` from the plane, or of the process behind it where one rises out of
  a notch (the condylar head, not a taller coronoid in front of it); the rebuilt minus the native, in
  the scanner's axes: ``height_diff_mm`` (+: rebuilt higher, along S), ``ap_diff_mm`` (+: further back,
  along P), ``lr_offset_diff_mm`` (the rebuilt's distance from the plane minus the native's).

Beyond ``POSTURE_MAX_ROLL_DEG`` / ``POSTURE_MAX_TURN_DEG``, or a condyle height or AP difference
beyond ``POSTURE_MAX_CONDYLE_HEIGHT_MM`` / ``POSTURE_MAX_CONDYLE_AP_MM`` (``tolerances.py``: what
healthy heads in real CTs give), the plane gets the warning ``repair_posture`` (not serious: a head
may lie tilted in the scanner; the user must see it and look). Frame LPS, mm.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import trimesh

from mandible_scaffold import tolerances as tol
from mandible_scaffold.checks import warning
from mandible_scaffold.repair.defect import unit

CODE = "repair_posture"


def plane_posture(normal) -> dict:
    """``roll_deg``, ``turn_deg`` (see the module) and ``tilt_deg`` (the normal's whole angle from the
    scanner's left-right axis) of a mid-sagittal plane's normal (3,)."""
    n = unit(normal)
    n = n if n[0] >= 0 else -n
    return {"roll_deg": float(np.degrees(np.arctan2(n[2], n[0]))),
            "turn_deg": float(np.degrees(np.arctan2(n[1], n[0]))),
            "tilt_deg": float(np.degrees(np.arccos(np.clip(n[0], -1.0, 1.0))))}


def condyle_centre(mesh: trimesh.Trimesh, plane: dict, side: str) -> Optional[np.ndarray]:
    """The condylar head's centre (3,) LPS mm on ``side`` ("left" or "right") of ``plane``, or None
    when the mesh has no bone that far out on that side (the condyle is gone).

    The head's top is the most superior-posterior vertex over ``POSTURE_CONDYLE_LATERAL_MM`` from the
    plane, unless a process behind it rises out of a notch (:func:`_posterior_process`): then that one.
    A coronoid taller than the condyle (a head tilted chin-down, a contour drawn higher in front) wins
    the score; the condyle is still the process behind the sigmoid notch. The centre is the mean of
    the side's vertices within ``POSTURE_CONDYLE_HEAD_MM`` below that top and as far from it along the
    plane's posterior direction: the head across its whole width."""
    n = unit(plane["normal"])
    n = n if n[0] >= 0 else -n
    sign = 1.0 if side == "left" else -1.0
    ap = unit(np.array([0.0, 1.0, 0.0]) - n[1] * n)    # posterior, in the plane
    si = np.cross(n, ap)                                 # superior (n x p = s for LPS)
    v = np.asarray(mesh.vertices, float)
    out = sign * ((v - np.asarray(plane["point"], float)) @ n) > tol.POSTURE_CONDYLE_LATERAL_MM
    if out.sum() < 10:
        return None
    side_v = v[out]
    score = side_v @ si + tol.POSTURE_CONDYLE_POSTERIOR_WEIGHT * (side_v @ ap)
    top = _posterior_process(side_v, int(np.argmax(score)), ap, si)
    # the head: the whole top of the process, not a ball round its highest vertex, which on a head
    # flattened by 2.5 mm slices lies anywhere along its width (the two annotators of one patient
    # then gave centres up to 9 mm apart; with the box, at most 2.8 mm)
    a, h = side_v @ ap, side_v @ si
    head = (h >= h[top] - tol.POSTURE_CONDYLE_HEAD_MM) & (np.abs(a - a[top]) <= tol.POSTURE_CONDYLE_HEAD_MM)
    return side_v[head].mean(axis=0)


def _posterior_process(v: np.ndarray, top: int, ap: np.ndarray, si: np.ndarray) -> int:
    """The condyle's top, an index into ``v`` (k, 3), the vertices on one side: where a process rises
    behind vertex ``top`` (``POSTURE_CONDYLE_PROCESS_GAP_MM`` to ``POSTURE_CONDYLE_PROCESS_MAX_GAP_MM``
    further back) out of an upper envelope that dips ``POSTURE_CONDYLE_NOTCH_MM`` below both (the
    sigmoid notch), the most superior-posterior vertex behind the notch's bottom (the same score as
    :func:`condyle_centre`'s), else ``top``. ``ap``, ``si``: the plane's posterior and superior directions.

    The same score on both sides of the notch keeps the pick where it is when the coronoid and the
    condyle score nearly alike: the process's highest vertex instead lay 12 mm in front of the
    condyle's top on a tilted OpenKBP head (pt_37), so a 1.5 mm bend that let the coronoid win moved
    the centre by 11 mm."""
    a, h = v @ ap, v @ si
    w = tol.POSTURE_CONDYLE_ENVELOPE_BIN_MM
    behind = np.flatnonzero(a > a[top] - 0.5 * w)        # holds ``top`` itself
    b = np.floor((a[behind] - a[top]) / w + 0.5).astype(int)
    env = np.full(b.max() + 1, -np.inf)
    np.maximum.at(env, b, h[behind])
    low, k_low, notch_at = np.inf, 0, None
    for k in np.flatnonzero(np.isfinite(env[1:])) + 1:   # bins a coarse grid misses take no part
        if k * w > tol.POSTURE_CONDYLE_PROCESS_MAX_GAP_MM:
            break
        if env[k] < low:
            low, k_low = env[k], k
        rise = min(h[top], env[k]) - low
        if k * w >= tol.POSTURE_CONDYLE_PROCESS_GAP_MM and rise >= tol.POSTURE_CONDYLE_NOTCH_MM:
            notch_at = k_low          # the notch's bottom: the process is the bone behind it
            break
    if notch_at is None:
        return top
    cand = behind[(b > notch_at) & (b * w <= tol.POSTURE_CONDYLE_PROCESS_MAX_GAP_MM)]
    return int(cand[np.argmax(h[cand] + tol.POSTURE_CONDYLE_POSTERIOR_WEIGHT * a[cand])])


def condyle_posture(original: trimesh.Trimesh, repaired: trimesh.Trimesh, plane: dict, side: str) -> Optional[dict]:
    """The rebuilt condyle (``repaired``, defect ``side``) against the native one (``original``, the
    other side), LPS mm; None when either is not found."""
    other = "right" if side == "left" else "left"
    native, rebuilt = condyle_centre(original, plane, other), condyle_centre(repaired, plane, side)
    if native is None or rebuilt is None:
        return None
    n = unit(plane["normal"])
    p = np.asarray(plane["point"], float)
    d = rebuilt - native
    return {"native_mm": native.tolist(), "rebuilt_mm": rebuilt.tolist(), "native_side": other,
            "height_diff_mm": float(d[2]), "ap_diff_mm": float(d[1]),
            "lr_offset_diff_mm": float(abs((rebuilt - p) @ n) - abs((native - p) @ n)),
            "distance_mm": float(np.linalg.norm(d))}


def _posture_warning(post: dict) -> Optional[dict]:
    why = []
    if abs(post["roll_deg"]) > tol.POSTURE_MAX_ROLL_DEG:
        why.append(f"rolled {post['roll_deg']:+.1f}° (its top leaning to the patient's "
                   f"{'right' if post['roll_deg'] > 0 else 'left'}; at most ±{tol.POSTURE_MAX_ROLL_DEG:g}°)")
    if abs(post["turn_deg"]) > tol.POSTURE_MAX_TURN_DEG:
        why.append(f"turned {post['turn_deg']:+.1f}° (the face to the patient's "
                   f"{'left' if post['turn_deg'] > 0 else 'right'}; at most ±{tol.POSTURE_MAX_TURN_DEG:g}°)")
    c = post.get("condyle")
    cond = []
    if c and abs(c["height_diff_mm"]) > tol.POSTURE_MAX_CONDYLE_HEIGHT_MM:
        cond.append(f"{abs(c['height_diff_mm']):.1f} mm {'higher' if c['height_diff_mm'] > 0 else 'lower'} "
                    f"(at most {tol.POSTURE_MAX_CONDYLE_HEIGHT_MM:g})")
    if c and abs(c["ap_diff_mm"]) > tol.POSTURE_MAX_CONDYLE_AP_MM:
        cond.append(f"{abs(c['ap_diff_mm']):.1f} mm further {'back' if c['ap_diff_mm'] > 0 else 'forward'} "
                    f"(at most {tol.POSTURE_MAX_CONDYLE_AP_MM:g})")
    if not why and not cond:
        return None
    msg = []
    if why:
        msg.append(f"the mid-sagittal plane is {' and '.join(why)} against the scanner's axes")
    if cond:
        msg.append(f"the rebuilt condyle sits {' and '.join(cond)} than the native one in the scanner's frame")
    return warning("repair_posture", "; ".join(msg) + (
        ". The mirror places the rebuilt side in the posture of the bone left: either the head lies so in the "
        "scanner (then nothing is wrong) or the remaining mandible has drifted (after an old resection), and the "
        "rebuilt half, with its condyle, is not where the joint is. Look at the CT's head position and at the "
        "rebuilt condyle before printing; give repair.plane (from the skull) if the plane must not follow the bone."))


def posture(plane: dict, original: Optional[trimesh.Trimesh] = None, repaired: Optional[trimesh.Trimesh] = None,
            side: Optional[str] = None, one_stump: bool = False) -> dict:
    """The posture record for ``plane.json`` (see the module): the plane's roll and turn and, for a
    one-stump repair (``one_stump``, defect ``side``), the rebuilt condyle against the native one;
    with ``bounds`` and ``warnings`` (``repair_posture`` when beyond them)."""
    out = {"frame": "scanner axes (LPS)", **plane_posture(plane["normal"]),
           "bounds": {"max_roll_deg": tol.POSTURE_MAX_ROLL_DEG, "max_turn_deg": tol.POSTURE_MAX_TURN_DEG,
                      "max_condyle_height_diff_mm": tol.POSTURE_MAX_CONDYLE_HEIGHT_MM,
                      "max_condyle_ap_diff_mm": tol.POSTURE_MAX_CONDYLE_AP_MM}}
    if one_stump and original is not None and repaired is not None and side in ("left", "right"):
        out["condyle"] = condyle_posture(original, repaired, plane, side)
    w = _posture_warning(out)
    out["warnings"] = [w] if w else []
    return out
