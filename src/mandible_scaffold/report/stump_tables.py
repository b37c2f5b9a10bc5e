"""Report tables of issue #28: the posture of the repair (``plane.json`` → ``posture``) and the cut
faces at the stumps (``prosthesis.qa.json`` → ``report.cut_faces``), in the case report's table form
``{"title", "columns", "rows" (display strings), "note"}`` (see :func:`case_report.case_tables`)."""

from __future__ import annotations

from typing import Mapping, Optional


def _f(value, digits: int = 1) -> str:
    if isinstance(value, bool) or value is None:
        return "–" if value is None else ("yes" if value else "no")
    if isinstance(value, (int, float)):
        return f"{value:.{digits}f}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_f(v, digits) for v in value) + "]"
    return str(value)


def posture_table(plane: Optional[Mapping]) -> Optional[dict]:
    """The plane's roll and turn against the scanner's axes and the rebuilt condyle against the native
    one; None without a ``posture`` record."""
    post = (plane or {}).get("posture")
    if not isinstance(post, Mapping):
        return None
    b = post.get("bounds") or {}
    rows = [["roll of the mid-sagittal plane (deg; +: its top leans to the patient's right)",
             _f(post.get("roll_deg")), f"±{_f(b.get('max_roll_deg'), 0)}"],
            ["turn of the mid-sagittal plane (deg; +: the face turns to the patient's left)",
             _f(post.get("turn_deg")), f"±{_f(b.get('max_turn_deg'), 0)}"]]
    c = post.get("condyle")
    if isinstance(c, Mapping):
        rows += [[f"native condyle ({c.get('native_side')}), LPS mm", _f(c.get("native_mm")), ""],
                 ["rebuilt condyle, LPS mm", _f(c.get("rebuilt_mm")), ""],
                 ["rebuilt − native height (mm; +: higher)", _f(c.get("height_diff_mm")),
                  f"±{_f(b.get('max_condyle_height_diff_mm'), 0)}"],
                 ["rebuilt − native antero-posterior (mm; +: further back)", _f(c.get("ap_diff_mm")),
                  f"±{_f(b.get('max_condyle_ap_diff_mm'), 0)}"],
                 ["rebuilt − native distance from the plane (mm)", _f(c.get("lr_offset_diff_mm")), ""]]
    return {"title": "Posture of the repair", "columns": ["quantity", "value", "bound"], "rows": rows,
            "note": "From plane.json (posture), in the scanner's axes. The mirror follows the posture of the bone "
                    "left: a plane rolled or turned beyond the bound, or a rebuilt condyle away from the native "
                    "one's height, is a tilted head or a drifted mandible; look before printing."}


def skull_table(plane: Optional[Mapping]) -> Optional[dict]:
    """With a CT, one stump: the skull's fossae and the plane they gave (``plane.json`` → ``skull``),
    the rebuilt condyle's distance from where the fossa puts it; None without a ``skull`` record."""
    sk = (plane or {}).get("skull")
    if not isinstance(sk, Mapping):
        return None
    rows = [["skull's fossae used for the plane", _f(sk.get("used")), ""]]
    if sk.get("reason"):
        rows.append(["why not", str(sk["reason"]), ""])
    fo = sk.get("fossa") or {}
    if fo.get("expected_condyle_mm") is not None:
        rows += [["intact condyle, LPS mm", _f(fo.get("intact_condyle_mm")), ""],
                 ["its reflection by the bone left's plane, LPS mm", _f(fo.get("reflected_condyle_mm")), ""],
                 ["where the fossa puts the lost condyle, LPS mm", _f(fo.get("expected_condyle_mm")), ""],
                 ["fossa registration: shift (mm) / RMS (mm)", f"{_f(fo.get('shift_mm'))} / {_f(fo.get('rms_mm'))}", ""]]
    cand = sk.get("candidate") or {}
    if cand:
        rows.append(["plane from the fossae against the bone left's (deg)", _f(cand.get("angle_to_bone_plane_deg")), ""])
    pc = sk.get("placement") or {}
    if pc:
        rows.append(["condyle bent into the fossa", _f(pc.get("applied")), ""])
        if pc.get("offset_length_mm") is not None:
            rows.append(["offset to the fossa's condyle (mm)" + ("" if pc.get("applied") else ", not applied"),
                         _f(pc.get("offset_length_mm")), f"≤ {_f((pc.get('bounds') or {}).get('max_offset_mm'))}"])
        if pc.get("applied"):
            rows.append(["the bend starts / is full at (mm along the surface from the cut)",
                         f"{_f(pc.get('start_mm'))} / {_f(pc.get('full_mm'))}", ""])
        if pc.get("reason"):
            rows.append(["why not bent", str(pc["reason"]), ""])
    chk = sk.get("fossa_check") or {}
    if chk:
        rows.append(["rebuilt condyle from where the fossa puts it (mm)", _f(chk.get("distance_mm")),
                     f"≤ {_f(chk.get('bound_mm'))}"])
    return {"title": "Skull and fossae (CT)", "columns": ["quantity", "value", "bound"], "rows": rows,
            "note": "From plane.json (skull). The intact side's fossa, reflected by the bone left's plane and "
                    "registered onto the other side's skull, shows where the lost condyle sat; the plane reflects "
                    "the intact condyle there and keeps the arch's reflection."}


def cut_face_table(prosthesis_qa: Optional[Mapping]) -> Optional[dict]:
    """One row per resection plane: the prosthesis's face against the stump's section there; None
    without a ``cut_faces`` record (or without planes)."""
    cf = ((prosthesis_qa or {}).get("report") or {}).get("cut_faces")
    if not isinstance(cf, Mapping) or not cf.get("faces"):
        return None
    rows = [[f"defect.planes[{f.get('plane')}]", _f(f.get("face_mm2"), 0), _f(f.get("stump_mm2"), 0),
             _f(None if f.get("overlap_share") is None else 100 * f["overlap_share"], 0), _f(f.get("shelf_mm2"), 0),
             _f(f.get("step_mm")), _f(f.get("bone_beyond_mm")), _f(f.get("passed"))] for f in cf["faces"]]
    b = cf.get("bounds") or {}
    return {"title": "Cut faces at the stumps", "rows": rows,
            "columns": ["plane", "prosthesis face (mm²)", "stump section (mm²)", "overlap (% of union)",
                        "shelf on no bone (mm²)", "step (mm)", "bone beyond the face (mm)", "passed"],
            "note": f"From prosthesis.qa.json (cut_faces). Bounds: step ≤ {_f(b.get('max_step_mm'))} mm, shelf ≤ "
                    f"{_f(b.get('max_shelf_mm2'), 0)} mm²; bone beyond the face is not bounded (the stump's tooth "
                    f"crowns stand beyond a prosthesis without teeth by design)."}


def stump_tables(plane: Optional[Mapping], prosthesis_qa: Optional[Mapping]) -> dict[str, dict]:
    """``{"posture": ..., "skull": ..., "cut_faces": ...}``, those that the case has."""
    out = {"posture": posture_table(plane), "skull": skull_table(plane), "cut_faces": cut_face_table(prosthesis_qa)}
    return {k: v for k, v in out.items() if v is not None}
