"""With a CT, one half of the mandible removed: does the skull's fossa put the rebuilt condyle where it was?
(issue #28, items 1b and 4)

Data: OpenKBP (A. Babier et al., "OpenKBP: The open-access knowledge-based planning grand challenge and
dataset", Medical Physics 48:5549-5561, 2021; repository ababier/open-kbp, MIT; CTs from TCIA),
../shared/data/openkbp_train: 112 radiotherapy CTs with the clinical mandible contour, 2.7-5.4 mm in the
plane, 1.5-3.3 mm between slices, dental metal in many.

For every CT (sides alternate: left for the 1st, 3rd, ... case, right for the others):

1. The contour's surface (segmentation.surface.mask_to_mesh), its own mid-sagittal plane P0
   (repair.symmetry.find_symmetry_plane) and its arch centreline (eval_repair.arch_centreline); the
   cut: a vertical body cut 25 mm along the arch from the symphysis (eval_repair's "half").
2. The half removed in the image: the contour's voxels beyond the cut on that side set to soft tissue
   (40 HU). Bone the contour leaves out (its rim on a coarse grid) stays, as a clinical contour leaves it.
3. The chain from the CT: segmentation.isolation.isolate_mandible (the defect excluded from its checks)
   -> mask_to_mesh (the largest shell) -> repair_model with the one cut as the defect, without the CT
   (the bone left's plane) and with it (``skull=``: the fossae).
4. The rebuilt condyle (repair.posture.condyle_centre on the repair, its plane) against the contour's
   condyle of that side (the same function on the contour's surface and P0).

Floor: the plain reflection of the contour's intact condyle across P0 (registered reflection)
against the contour's condyle of the removed side: the patient's asymmetry and the coarse grid. The
target: one voxel diagonal of each CT (sqrt(sx^2 + sy^2 + sz^2)).

Usage:  python benchmarks/eval_half_removed.py [--cases N] [--start K] [--jsonl OUT] [--png DIR]
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from eval_repair import arch_centreline, at, frame  # noqa: E402
from mandible_scaffold.config import DefectSettings, RepairSettings, SegmentationSettings  # noqa: E402
from mandible_scaffold.ct.readers import read_volume_file  # noqa: E402
from mandible_scaffold.errors import ScaffoldError  # noqa: E402
from mandible_scaffold.repair.defect import unit  # noqa: E402
from mandible_scaffold.repair.model import repair_model  # noqa: E402
from mandible_scaffold.repair.posture import condyle_centre  # noqa: E402
from mandible_scaffold.repair.symmetry import find_symmetry_plane  # noqa: E402
from mandible_scaffold.segmentation.isolation import isolate_mandible  # noqa: E402
from mandible_scaffold.segmentation.surface import mask_to_mesh  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "openkbp_train"
SOFT_TISSUE_HU = 40
SKULL: dict = {}   # repair.skull settings (--skull KEY=VALUE)
CUT_FACES = False  # --cut-faces
LABELS: list = []  # --labels: the repairs to run (default all)


def _apply(M, x):
    M = np.asarray(M, float)
    return np.asarray(x, float) @ M[:3, :3].T + M[:3, 3]


def half_cut(mesh, plane, side_sign):
    """The defect dict of a vertical body cut 25 mm along the arch, and the unit normal into the
    removed half."""
    s, cs, tan = arch_centreline(mesh, plane)
    e_si = frame(plane)[2]
    tan = unit(tan - (tan @ e_si)[:, None] * e_si)
    pa, ta = at(s, cs, tan, side_sign * 25.0)
    into = side_sign * ta                    # the arch runs from the right (s < 0) to the left (s > 0)
    side = "left" if side_sign > 0 else "right"
    return dict(planes=[dict(point=pa.tolist(), normal=into.tolist())], side=side), pa, into


def remove_half(ct, contour, plane, pa, into, side_sign):
    """The CT with the contour's voxels beyond the cut on the defect side set to soft tissue, how
    many, and those voxels (bool on the CT grid)."""
    ijk = np.argwhere(contour)
    x = ct.index_to_world(ijk)
    n, p0 = unit(plane["normal"]), np.asarray(plane["point"], float)
    n = n if n[0] >= 0 else -n                                   # to the patient's left (LPS)
    gone = ((x - pa) @ into > 0) & (side_sign * ((x - p0) @ n) > 0)
    data = np.array(ct.data, copy=True)
    idx = ijk[gone]
    data[idx[:, 0], idx[:, 1], idx[:, 2]] = SOFT_TISSUE_HU
    mask = np.zeros(ct.shape, bool)
    mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return ct.with_data(data), int(gone.sum()), mask


def exclusion(vol, pa, into, margin_mm: float = 5.0):
    """Voxels beyond the cut (``into``), grown by ``margin_mm``: the defect kept out of the segmentation's
    checks. (segmentation.quality.defect_exclusion orients one plane away from the bone's centroid,
    which lies beyond a cut 25 mm from the symphysis: it excluded the front, 98 % of the bone.)"""
    ijk = np.indices(vol.shape).reshape(3, -1).T
    return (((vol.index_to_world(ijk) - pa) @ into) >= -margin_mm).reshape(vol.shape)


def largest_shell(mesh):
    parts = mesh.split(only_watertight=True)
    return max(parts, key=lambda m: m.volume) if len(parts) else mesh


def chain(orig, ds, hu, truth, P0, side, prefix, out, cmesh=None) -> dict:
    """The one-stump repair of ``orig`` without the CT (``bone``), with it and the condyle left at the
    plane's reflection (``skull``: repair.skull.place_condyle false) and with the condyle bent into the
    fossa (``placed``); the rebuilt condyle against ``truth`` (mm), the skull's report and, with the
    contour ``cmesh``, the surface distances over the removed half (the contour's region) and, with
    CUT_FACES, the prosthesis's cut-face check; keys prefixed by ``prefix``."""
    row = {}
    for label, skull, place in (("bone", None, False), ("skull", hu, False), ("placed", hu, True)):
        if LABELS and label not in LABELS:
            continue
        t1 = time.time()
        try:
            rs = RepairSettings(skull={**SKULL, "place_condyle": place})
            rep, _, report = repair_model(orig, ds, rs, skull=skull)
        except ScaffoldError as exc:
            row[f"{prefix}_{label}_error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
            continue
        pl = report["plane"]
        c = condyle_centre(rep, pl, side)
        row[f"{prefix}_{label}_condyle_mm"] = None if c is None else float(np.linalg.norm(c - truth))
        row[f"{prefix}_{label}_s"] = round(time.time() - t1, 1)
        row[f"{prefix}_{label}_angle_to_P0_deg"] = float(np.degrees(np.arccos(min(1, abs(unit(pl["normal"]) @ unit(P0["normal"]))))))
        row[f"{prefix}_{label}_self_intersecting"] = report.get("self_intersecting_faces")
        out[f"{prefix}_{label}"] = (rep, pl, c)
        if cmesh is not None:
            row.update(surface_rows(rep, cmesh, ds, P0, f"{prefix}_{label}"))
        if CUT_FACES and label != "bone":
            row.update(cut_face_rows(rep, orig, ds, pl, f"{prefix}_{label}"))
        if label == "placed":
            pc = (pl.get("skull") or {}).get("placement") or {}
            row.update({f"{prefix}_place_{k}": pc.get(k) for k in ("applied", "offset_length_mm", "offset_lateral_mm",
                                                                   "reason", "start_mm", "full_mm", "max_gradient",
                                                                   "residual_mm")})
        if label == "skull":
            sk = pl.get("skull") or {}
            row[f"{prefix}_skull_used"] = bool(sk.get("used"))
            row[f"{prefix}_skull_reason"] = sk.get("reason")
            fo = sk.get("fossa") or {}
            row.update({f"{prefix}_fossa_{k2}": fo.get(k2) for k2 in ("shift_mm", "rms_mm", "rotation_deg",
                                                                      "template_points", "target_points")})
            if fo.get("expected_condyle_mm") is not None:
                row[f"{prefix}_fossa_expected_mm"] = float(np.linalg.norm(np.asarray(fo["expected_condyle_mm"]) - truth))
            if sk.get("candidate"):
                row[f"{prefix}_candidate_angle_deg"] = sk["candidate"]["angle_to_bone_plane_deg"]
                row[f"{prefix}_condyle_residual_mm"] = sk["candidate"]["condyle_residual_mm"]
    return row


def surface_rows(rep, cmesh, ds, P0, key: str) -> dict:
    """Mean and HD95 (mm) of the repair against the contour over the removed half (the contour's region
    for the cut, with its own plane P0: the same for every repair of a CT)."""
    from eval_repair import surface_metrics
    from mandible_scaffold.repair.defect import defect_region

    try:
        m = surface_metrics(rep, cmesh, defect_region(cmesh, ds, P0))
    except (ScaffoldError, ValueError) as exc:
        return {f"{key}_surface_error": str(exc)[:120]}
    return {f"{key}_hd95_mm": m["hd95_mm"], f"{key}_mean_mm": m["mean_mm"]}


def cut_face_rows(rep, orig, ds, plane, key: str) -> dict:
    """The prosthesis stage's cut-face check (teeth none) of the repair against the bone left."""
    from mandible_scaffold.config import ProsthesisSettings
    from mandible_scaffold.repair.defect import defect_region
    from mandible_scaffold.scaffold.cut_faces import check_cut_faces
    from mandible_scaffold.scaffold.prosthesis import make_prosthesis

    try:
        region = defect_region(rep, ds, plane)
        pros, _ = make_prosthesis(rep, region, ProsthesisSettings(teeth="none"), plane=plane)
        cf = check_cut_faces(pros, orig, region)
    except (ScaffoldError, ValueError) as exc:
        return {f"{key}_cut_face_error": str(exc)[:120]}
    f = cf["faces"][0] if cf["faces"] else {}
    return {f"{key}_cut_face_passed": all(x["passed"] for x in cf["faces"]),
            f"{key}_cut_face_step_mm": f.get("step_mm"), f"{key}_cut_face_shelf_mm2": f.get("shelf_mm2"),
            f"{key}_cut_face_overlap": f.get("overlap_share")}


def one(ct_file: str, k: int, png: str | None = None, mask_only: bool = False, ct_only: bool = False) -> dict:
    name = Path(ct_file).name.replace("_ct.nii.gz", "")
    t0 = time.time()
    ct = read_volume_file(ct_file)
    lab = read_volume_file(ct_file.replace("_ct.nii.gz", "_mandible.nii.gz"))
    contour = lab.data > 0
    cmesh = mask_to_mesh(lab.with_data(contour))
    P0 = find_symmetry_plane(cmesh)
    sign = 1.0 if k % 2 == 0 else -1.0
    side, other = ("left", "right") if sign > 0 else ("right", "left")
    defect, pa, into = half_cut(cmesh, P0, sign)
    truth = condyle_centre(cmesh, P0, side)
    intact_c = condyle_centre(cmesh, P0, other)
    diag = float(np.linalg.norm(ct.spacing))
    row = dict(case=name, side=side, spacing_mm=ct.spacing.round(3).tolist(), voxel_diagonal_mm=diag)
    if truth is None or intact_c is None:
        raise ScaffoldError("the contour has no condyle on one side (condyle_centre)")
    row["floor_mm"] = float(np.linalg.norm(_apply(P0["transform"], intact_c) - truth))
    hu, removed, gone = remove_half(ct, contour, P0, pa, into, sign)
    row["removed_voxels"] = removed
    ds = DefectSettings(**defect)
    out = {}
    # the contour as the segmentation (the mask chain, with the CT beside it): the plane and the fossa alone
    if not ct_only:
        left = largest_shell(mask_to_mesh(lab.with_data(contour & ~gone)))
        row.update(chain(left, ds, hu, truth, P0, side, "mask", out, cmesh))
    if not mask_only:
        try:
            mask, _ = isolate_mandible(hu, SegmentationSettings(), exclude=exclusion(hu, pa, into))
            orig = largest_shell(mask_to_mesh(mask.with_data(mask.data > 0)))
            seg_intact = condyle_centre(orig, P0, other)
            row["ct_intact_condyle_seg_mm"] = None if seg_intact is None else float(np.linalg.norm(seg_intact - intact_c))
            row.update(chain(orig, ds, hu, truth, P0, side, "ct", out, cmesh))
        except ScaffoldError as exc:
            row["ct_error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
    row["seconds"] = round(time.time() - t0, 1)
    if png:
        render(Path(png) / f"{name}.png", cmesh, out, truth, row)
    return row


def render(path: Path, cmesh, out: dict, truth, row: dict) -> None:
    """Front and top views: the contour (grey), the repair without (blue) and with the skull
    (orange), the contour's condyle (black x) and the rebuilt ones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(14, 7))
    for ax, (i, j, lab) in zip(axes, ((0, 2, "front (x L, z S)"), (0, 1, "top (x L, y P)"))):
        v = cmesh.vertices[::3]
        ax.scatter(v[:, i], v[:, j], s=1, c="0.75", label="contour")
        for label, col in (("mask_bone", "tab:blue"), ("mask_skull", "tab:orange"), ("mask_placed", "tab:red"),
                           ("ct_skull", "tab:green")):
            if label not in out:
                continue
            rep, pl, c = out[label]
            w = rep.vertices[::3]
            ax.scatter(w[:, i], w[:, j], s=0.5, c=col, alpha=0.4, label=f"repair ({label})")
            if c is not None:
                ax.plot(c[i], c[j], "o", c=col, ms=9, mec="k")
        ax.plot(truth[i], truth[j], "kx", ms=12, mew=3, label="contour condyle")
        ax.set_aspect("equal")
        ax.set_title(lab)
    axes[0].legend(loc="lower left", fontsize=8, markerscale=3)
    fmt = lambda key: f"{row[key]:.1f}" if row.get(key) is not None else "-"   # noqa: E731
    fig.suptitle(f"{row['case']} ({row['side']} half removed): rebuilt condyle off by {fmt('mask_bone_condyle_mm')} mm "
                 f"(contour left, bone's plane), {fmt('mask_skull_condyle_mm')} mm (with the fossae),\n"
                 f"{fmt('ct_skull_condyle_mm')} mm (from the CT, fossae); floor {row['floor_mm']:.1f}, "
                 f"voxel diagonal {row['voxel_diagonal_mm']:.1f} mm. OpenKBP (Babier et al., Med Phys 2021), CTs from TCIA")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def summary(rows: list[dict], failed: list) -> None:
    print(f"\n{len(rows) + len(failed)} CTs: {len(rows)} run, {len(failed)} failed before the repair")
    keys = ["floor_mm"] + [f"{p}_{k}" for p in ("mask", "ct") for k in ("bone_condyle_mm", "skull_condyle_mm",
                                                                        "placed_condyle_mm", "fossa_expected_mm")]
    for key in keys + ["ct_intact_condyle_seg_mm"]:
        have = [r for r in rows if r.get(key) is not None]
        if have:
            v = np.array([r[key] for r in have])
            within = np.mean([r[key] <= r["voxel_diagonal_mm"] for r in have])
            print(f"{key:26s} n={len(v):3d} median {np.median(v):5.2f} P90 {np.percentile(v, 90):5.2f} "
                  f"max {v.max():5.2f}  within one voxel diagonal: {100 * within:.0f} %")
    for p in ("mask", "ct"):
        placement_summary(rows, p)
        pair = [r for r in rows if r.get(f"{p}_bone_condyle_mm") is not None and r.get(f"{p}_skull_condyle_mm") is not None]
        if pair:
            d = np.array([r[f"{p}_skull_condyle_mm"] - r[f"{p}_bone_condyle_mm"] for r in pair])
            print(f"{p}: with the skull nearer the contour's condyle in {int((d < 0).sum())} of {len(pair)}, farther in "
                  f"{int((d > 0).sum())}; change median {np.median(d):+.2f} mm (P10 {np.percentile(d, 10):+.2f}, "
                  f"P90 {np.percentile(d, 90):+.2f})")
            sym = [r for r in pair if r["floor_mm"] <= r["voxel_diagonal_mm"]]
            for key in ("bone", "skull"):
                v = np.array([r[f"{p}_{key}_condyle_mm"] for r in sym])
                if len(v):
                    print(f"  {p} {key}, the {len(sym)} CTs whose floor is within a voxel diagonal: median {np.median(v):.2f} "
                          f"P90 {np.percentile(v, 90):.2f}, within one voxel diagonal "
                          f"{100 * np.mean([r[f'{p}_{key}_condyle_mm'] <= r['voxel_diagonal_mm'] for r in sym]):.0f} %")
        ran = [r for r in rows if f"{p}_skull_used" in r]
        print(f"{p}: skull used in {sum(bool(r[f'{p}_skull_used']) for r in ran)} of {len(ran)}")
        for r in ran:
            if not r[f"{p}_skull_used"]:
                print("  not used:", r["case"], r.get(f"{p}_skull_reason"))
        for r in rows:
            for k in (f"{p}_error", f"{p}_bone_error", f"{p}_skull_error"):
                if r.get(k):
                    print(f"  {k}:", r["case"], r[k])
    for f in failed:
        print("  failed:", *f)


def placement_summary(rows: list[dict], p: str) -> None:
    """The placed condyle against the unplaced (skull) repair: applied, its effect on the condyle, the
    surface distances over the removed half and the cut-face check."""
    ran = [r for r in rows if f"{p}_place_applied" in r]
    if not ran:
        return
    print(f"{p}: condyle placed in {sum(bool(r[f'{p}_place_applied']) for r in ran)} of {len(ran)} (skull used in "
          f"{sum(bool(r.get(f'{p}_skull_used')) for r in ran)})")
    for r in ran:
        if r.get(f"{p}_skull_used") and not r[f"{p}_place_applied"]:
            print("  not placed:", r["case"], r.get(f"{p}_place_reason"))
    off = np.array([r[f"{p}_place_offset_length_mm"] for r in ran if r.get(f"{p}_place_offset_length_mm") is not None])
    if len(off):
        print(f"  offset asked: median {np.median(off):.2f} P90 {np.percentile(off, 90):.2f} max {off.max():.2f} mm")
    pair = [r for r in ran if r.get(f"{p}_placed_condyle_mm") is not None and r.get(f"{p}_skull_condyle_mm") is not None]
    if pair:
        d = np.array([r[f"{p}_placed_condyle_mm"] - r[f"{p}_skull_condyle_mm"] for r in pair])
        print(f"  placed vs not: nearer the contour's condyle in {int((d < -0.05).sum())} of {len(pair)}, farther in "
              f"{int((d > 0.05).sum())}; change median {np.median(d):+.2f} mm")
    for key in ("hd95_mm", "mean_mm"):
        for lab in ("bone", "skull", "placed"):
            v = np.array([r[f"{p}_{lab}_{key}"] for r in rows if r.get(f"{p}_{lab}_{key}") is not None])
            if len(v):
                print(f"  {lab:6s} {key} over the removed half: median {np.median(v):.2f} P90 {np.percentile(v, 90):.2f} "
                      f"max {v.max():.2f} (n={len(v)})")
        both = [r for r in rows if r.get(f"{p}_placed_{key}") is not None and r.get(f"{p}_skull_{key}") is not None]
        if both:
            d = np.array([r[f"{p}_placed_{key}"] - r[f"{p}_skull_{key}"] for r in both])
            print(f"  placed - skull {key}: median {np.median(d):+.2f} P90 {np.percentile(d, 90):+.2f} max {d.max():+.2f}")
    for lab in ("skull", "placed"):
        cf = [r for r in rows if f"{p}_{lab}_cut_face_passed" in r]
        if cf:
            print(f"  {lab} cut-face check passed in {sum(bool(r[f'{p}_{lab}_cut_face_passed']) for r in cf)} of {len(cf)}"
                  f" (max step {max((r.get(f'{p}_{lab}_cut_face_step_mm') or 0) for r in cf):.2f} mm)")
        si = [r.get(f"{p}_{lab}_self_intersecting") for r in rows if r.get(f"{p}_{lab}_self_intersecting") is not None]
        if si:
            print(f"  {lab} repairs crossing themselves: {sum(1 for x in si if x)} of {len(si)}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=0, help="at most N CTs (0: all)")
    ap.add_argument("--start", type=int, default=0, help="skip the first K CTs")
    ap.add_argument("--jsonl", default="", help="append one JSON line per CT")
    ap.add_argument("--png", default="", help="render every case into this folder")
    ap.add_argument("--summary", default="", help="only summarise a JSONL written before")
    ap.add_argument("--skull", action="append", default=[], help="a repair.skull setting, KEY=VALUE")
    ap.add_argument("--mask-only", action="store_true", help="only the contour as the segmentation (no CT chain)")
    ap.add_argument("--ct-only", action="store_true", help="only the chain from the CT (no contour chain)")
    ap.add_argument("--labels", default="", help="the repairs to run, of bone,skull,placed (default: all)")
    ap.add_argument("--cut-faces", action="store_true", help="also the prosthesis's cut-face check of the repairs "
                                                             "with the skull (placed and not)")
    ap.add_argument("--loo-shape-model", action="store_true",
                    help="the one-stump plane's shape model without the CT's patient (the packaged model holds "
                         "every OpenKBP contour, so without this flag its plane is an in-sample figure)")
    args = ap.parse_args(argv)
    SKULL.update({k: (v if k == "fit" else (v.lower() == "true") if k.startswith("place_") else float(v))
                  for k, v in (a.split("=") for a in args.skull)})
    global CUT_FACES
    CUT_FACES = args.cut_faces
    LABELS.extend(x for x in args.labels.split(",") if x)
    if args.summary:
        rows = [json.loads(x) for x in Path(args.summary).read_text().splitlines() if x.strip()]
        summary([r for r in rows if "error" not in r], [(r["case"], r["error"]) for r in rows if "error" in r])
        return 0
    files = sorted(glob.glob(str(DATA / "*_ct.nii.gz")), key=lambda f: int(f.split("pt_")[1].split("_")[0]))
    files = files[args.start:]
    if args.cases:
        files = files[:args.cases]
    rows, failed = [], []
    for k, f in enumerate(files, start=args.start):
        try:
            if args.loo_shape_model:
                loo_shape_model(f)
            rows.append(one(f, k, args.png or None, args.mask_only, args.ct_only))
            line = rows[-1]
        except (ScaffoldError, ValueError) as exc:
            failed.append((Path(f).name, f"{type(exc).__name__}: {str(exc)[:200]}"))
            line = {"case": Path(f).name.replace("_ct.nii.gz", ""), "error": failed[-1][1]}
        print(json.dumps(line), flush=True)
        if args.jsonl:
            with open(args.jsonl, "a") as fh:
                fh.write(json.dumps(line) + "\n")
    summary(rows, failed)
    return 0


def loo_shape_model(ct_file: str) -> Path:
    """The shape model without this CT's patient (its contour and its mirror image), built from the
    correspondences cached by ``shape_model build --cache`` and made the one the repair loads."""
    from mandible_scaffold.repair import shape_model as sm

    patient = "openkbp_" + "_".join(Path(ct_file).name.split("_")[1:3])
    cache = ROOT / "benchmarks" / "out" / "shape_model"
    out = cache / f"loo_{patient}.npz"
    if not out.exists():
        sm.build_model(ROOT.parent / "shared" / "data", out, cache, exclude_patients=(patient,), cached_only=True)
    sm.MODEL_FILE = out
    return out


if __name__ == "__main__":
    sys.exit(main())
