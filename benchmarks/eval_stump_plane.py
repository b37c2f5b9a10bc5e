"""One-stump plane sources on the 14 shared masks (issue 28, item 1a): the plane of the arch left
(the repair's symmetry fit) and of the shape model fitted to the bone left, leave one patient out,
each against the intact mandible's own plane.

For every mask and one-stump kind (half, ramus: the cuts of eval_repair.defects_for) the cut mandible
is made as eval_repair makes it; then

* ``arch``: :func:`repair.symmetry.find_symmetry_plane` with the defect region left out (what the
  repair uses today);
* ``sm``: :func:`repair.plane_sources.shape_model_plane`: the model without the patient
  (eval_repair.loo_shape_model: both annotators and the mirror images left out) fitted to the bone
  left, started on the arch plane, the fitted instance's own symmetry plane;
* ``sm_default``: the same with two starts only (the default and the arch plane, no turns);
* ``combined``: :func:`repair.plane_sources.combine_planes` of arch and sm with the sigmas in
  ``tolerances.PLANE_SOURCE_SIGMA``.

Per plane: its angle to the intact plane (deg), its offset at the intact plane's point (mm), the
placement of the substitute (eval_repair.placement_mm: mean distance between where it and the intact
plane put the bone that becomes the rebuilt part) and the condyle it gives (the intact healthy
condyle reflected across it, against the intact condyle on the defect side, mm); for the model also
its own predicted condyle (the instance's condylar head) against the intact one.

Usage: python benchmarks/eval_stump_plane.py [--case NAMES] [--only half,ramus] [--json OUT]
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
sys.path.insert(0, str(ROOT / "benchmarks"))

import eval_repair as er  # noqa: E402
from mandible_scaffold import tolerances as tol  # noqa: E402
from mandible_scaffold.config import DefectSettings  # noqa: E402
from mandible_scaffold.repair import plane_sources as ps  # noqa: E402
from mandible_scaffold.repair import shape_model as sm  # noqa: E402
from mandible_scaffold.repair.defect import build_region, defect_region, to_manifold, to_trimesh  # noqa: E402
from mandible_scaffold.repair.posture import condyle_centre  # noqa: E402
from mandible_scaffold.repair.symmetry import find_symmetry_plane, reflection_matrix  # noqa: E402


def measure(plane, plane0, intact, region, side):
    M0 = np.asarray(plane0["transform"], float)
    S = reflection_matrix(plane["point"], ps._plus_x(plane["normal"]))
    other = "right" if side == "left" else "left"
    healthy, truth = condyle_centre(intact, plane0, other), condyle_centre(intact, plane0, side)
    cond = float(np.linalg.norm(S[:3, :3] @ healthy + S[:3, 3] - truth))
    return dict(deg=er.plane_angle_deg(plane["normal"], plane0["normal"]),
                off_mm=abs(ps.plane_offset(plane["point"], plane["normal"], plane0["point"])),
                place_mm=er.placement_mm(intact, region, M0, S)[0], condyle_mm=cond)


def plane_slab(plane, centre, size_mm: float = 110.0, thick_mm: float = 0.6) -> trimesh.Trimesh:
    """A thin box along ``plane`` about ``centre`` projected onto it, for renders."""
    n = ps._plus_x(plane["normal"])
    c = np.asarray(centre, float)
    c = c - ((c - np.asarray(plane["point"], float)) @ n) * n
    T = np.eye(4)
    T[:3, :3] = np.column_stack([n, ps.unit(np.cross([0.0, 0.0, 1.0], n)), np.cross(n, ps.unit(np.cross([0.0, 0.0, 1.0], n)))])
    T[:3, 3] = c
    return trimesh.creation.box((thick_mm, size_mm, size_mm), transform=T)


def render_half(name, intact, plane0, cut, ds, out_dir: Path) -> list[dict]:
    """Repairs of the half cut with the arch plane alone and with the combined plane (the model without
    the patient), rendered top and front against the intact mandible with the planes as slabs (green:
    the intact mandible's, red: the arch's, blue: the shape model's, black: the combination).
    Returns the rows (surface distances of each)."""
    from mandible_scaffold.config import RepairSettings
    from mandible_scaffold.report.render import render_mesh
    from mandible_scaffold.repair.model import repair_model

    region = defect_region(intact, ds, plane0)
    rows = []
    for mode in ("off", "on"):
        rep, _, rpt = repair_model(cut, ds, RepairSettings(symmetry={"shape_model": mode}))
        pl = rpt["plane"]
        c = intact.centroid
        slabs = [plane_slab(plane0, c)]
        for src in pl.get("sources") or []:
            slabs.append(plane_slab(src, c))
        if mode == "on":
            slabs.append(plane_slab(pl, c))
        cols = [(0.73, 0.73, 0.73, 1.0), (0.9, 0.4, 0.1, 0.55), (0.1, 0.7, 0.1, 0.5), (0.85, 0.1, 0.1, 0.5), (0.1, 0.2, 0.9, 0.5),
                (0.0, 0.0, 0.0, 0.6)][: 2 + len(slabs)]
        labels = ["intact", "repair", "intact plane", "arch plane", "shape-model plane", "combined"][: 2 + len(slabs)]
        met = er.surface_metrics(rep, intact, region)
        title = (f"{name} half, shape model {mode}: plane {er.plane_angle_deg(pl['normal'], plane0['normal']):.1f} deg off, "
                 f"mean {met['mean_mm']:.2f} / HD95 {met['hd95_mm']:.2f} mm")
        render_mesh([intact, rep, *slabs], out_dir / f"stump_{name}_half_{mode}.png", views=("top", "front"),
                    colors=cols, labels=labels, title=title, size_px=520)
        rows.append(dict(case=name, mode=mode, **met))
        print(title, flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="")
    ap.add_argument("--only", default="half,ramus")
    ap.add_argument("--json", default="")
    ap.add_argument("--render", default="", help="only render the half repairs of these masks (comma list) into "
                                                  "--png, arch plane alone and combined")
    ap.add_argument("--png", default="/tmp/stump_png")
    args = ap.parse_args(argv)
    files = sorted(glob.glob(str(er.MASKS / "*.nrrd")))
    wanted = [w for w in args.case.split(",") if w]
    rows = []
    for ci, f in enumerate(files):
        name = Path(f).stem.replace("validation_", "")
        if wanted and not any(w in name for w in wanted):
            continue
        intact = er.mask_mesh(f)
        plane0 = find_symmetry_plane(intact)
        sign = 1 if ci % 2 == 0 else -1
        defs = er.defects_for(intact, plane0, sign)
        model = sm.load_model(er.loo_shape_model(name))
        if args.render:
            if any(w in name for w in args.render.split(",")):
                ds = DefectSettings(**defs["half"])
                cut = to_trimesh(to_manifold(intact, "intact") - defect_region(intact, ds, plane0).manifold)
                Path(args.png).mkdir(parents=True, exist_ok=True)
                render_half(name, intact, plane0, cut, ds, Path(args.png))
            continue
        for kind in args.only.split(","):
            if kind not in defs:
                continue
            t0 = time.time()
            ds = DefectSettings(**defs[kind])
            region = defect_region(intact, ds, plane0)
            cut = to_trimesh(to_manifold(intact, "intact") - region.manifold)
            region0 = build_region(cut, ds, None)
            arch = find_symmetry_plane(cut, exclude=region0)
            t1 = time.time()
            smp = ps.shape_model_plane(cut, region0, init_plane=arch, model=model)
            t2 = time.time()
            smd = ps.shape_model_plane(cut, region0, init_plane=arch, model=model, turns_deg=(0.0,))
            row = dict(case=name, defect=kind, side=ds.side, arch_s=t1 - t0, sm_s=t2 - t1, starts=smp["fit"]["starts_rms_mm"],
                       sm_rms=smp["fit"]["rms_mm"], sm_mahal=smp["fit"]["mahalanobis"],
                       smd_rms=smd["fit"]["rms_mm"])
            for label, pl in (("arch", arch), ("sm", smp), ("sm_default", smd)):
                for k, v in measure(pl, plane0, intact, region, ds.side).items():
                    row[f"{label}_{k}"] = v
            other = "right" if ds.side == "left" else "left"
            row.update(planes={lab: {"point": list(map(float, pl["point"])), "normal": list(map(float, pl["normal"]))}
                               for lab, pl in (("intact", plane0), ("arch", arch), ("sm", smp))},
                       arch_jackknife_deg=arch.get("jackknife_deg"),
                       condyles={"healthy": condyle_centre(intact, plane0, other).tolist(),
                                 "truth": condyle_centre(intact, plane0, ds.side).tolist()})
            inst = trimesh.Trimesh(smp["instance"], model.faces, process=False)
            pc = condyle_centre(inst, plane0, ds.side)
            tc = condyle_centre(intact, plane0, ds.side)
            row["sm_own_condyle_mm"] = float(np.linalg.norm(pc - tc)) if pc is not None else float("nan")
            if kind in tol.PLANE_SOURCE_SIGMA:
                sig = tol.PLANE_SOURCE_SIGMA[kind]
                comb = ps.combine_planes([
                    {"source": "arch", "point": arch["point"], "normal": arch["normal"],
                     "sigma_deg": sig["arch"][0], "sigma_mm": sig["arch"][1]},
                    {"source": "shape_model", "point": smp["point"], "normal": smp["normal"],
                     "sigma_deg": sig["shape_model"][0], "sigma_mm": sig["shape_model"][1]}], at=arch["point"])
                for k, v in measure(comb, plane0, intact, region, ds.side).items():
                    row[f"combined_{k}"] = v
                row["combined_disagrees"] = comb["disagrees"]
                row["pair_angle_deg"] = comb["agreement"][0]["angle_deg"]
                row["pair_offset_mm"] = comb["agreement"][0]["offset_mm"]
            rows.append(row)
            print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()
                   if k not in ("planes", "condyles")}, flush=True)
    labels = ["arch", "sm", "sm_default", "combined"]
    print("\n| kind | plane | n | angle deg med / max | offset mm med | placement mm med / max | "
          "condyle (reflected) mm med / max | condyle within 3 mm |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in args.only.split(","):
        sel = [r for r in rows if r["defect"] == kind]
        for lab in labels:
            if not sel or f"{lab}_deg" not in sel[0]:
                continue
            a = np.array([r[f"{lab}_deg"] for r in sel])
            o = np.array([r[f"{lab}_off_mm"] for r in sel])
            p = np.array([r[f"{lab}_place_mm"] for r in sel])
            c = np.array([r[f"{lab}_condyle_mm"] for r in sel])
            print(f"| {kind} | {lab} | {len(sel)} | {np.median(a):.2f} / {a.max():.2f} | {np.median(o):.2f} | "
                  f"{np.median(p):.2f} / {p.max():.2f} | {np.median(c):.2f} / {c.max():.2f} | "
                  f"{int(np.sum(c <= 3.0))} of {len(sel)} |")
        if sel:
            oc = np.array([r["sm_own_condyle_mm"] for r in sel])
            print(f"| {kind} | model's own condyle | {len(sel)} | | | | {np.nanmedian(oc):.2f} / {np.nanmax(oc):.2f} | "
                  f"{int(np.sum(oc <= 3.0))} of {len(sel)} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
