"""Render the rebuilt condyle placed into its fossa (issue #28, repair.skull.place_condyle) for one OpenKBP
CT with a half removed: the skull near the lost joint (a 10 mm slab through where the fossa puts the
condyle, side and front), the repair with the condyle at the plane's reflection (before) and bent into
the fossa (after), the contour; and the whole repair coloured by how far the bend moved it (zero at the
cut). The contour, less the removed half, is the segmentation; the shape model leaves the CT's patient
out (as ``eval_half_removed.py --loo-shape-model``).

Data: OpenKBP (A. Babier et al., Medical Physics 48:5549-5561, 2021; CTs from TCIA).

Usage:  python benchmarks/show_condyle_placement.py CASE_NUMBER SIDE OUT.png     (e.g. 9 right out.png)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import eval_half_removed as ev  # noqa: E402
from mandible_scaffold.config import DefectSettings, RepairSettings, SkullSettings  # noqa: E402
from mandible_scaffold.ct.readers import read_volume_file  # noqa: E402
from mandible_scaffold.repair.model import repair_model  # noqa: E402
from mandible_scaffold.repair.posture import condyle_centre  # noqa: E402
from mandible_scaffold.repair.skull import skull_surface  # noqa: E402
from mandible_scaffold.repair.symmetry import find_symmetry_plane  # noqa: E402
from mandible_scaffold.segmentation.surface import mask_to_mesh  # noqa: E402


def _slab(x, centre, axis: int, half: float = 5.0):
    return np.abs(x[:, axis] - centre[axis]) < half


def main(pt: str, side: str, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from trimesh.proximity import closest_point

    f = str(ev.DATA / f"train-pats_pt_{pt}_ct.nii.gz")
    ev.loo_shape_model(f)
    ct, lab = read_volume_file(f), read_volume_file(f.replace("_ct.nii", "_mandible.nii"))
    contour = lab.data > 0
    cmesh = mask_to_mesh(lab.with_data(contour))
    P0 = find_symmetry_plane(cmesh)
    sign = 1.0 if side == "left" else -1.0
    defect, pa, into = ev.half_cut(cmesh, P0, sign)
    truth = condyle_centre(cmesh, P0, side)
    hu, _, gone = ev.remove_half(ct, contour, P0, pa, into, sign)
    left = ev.largest_shell(mask_to_mesh(lab.with_data(contour & ~gone)))
    ds = DefectSettings(**defect)
    reps = {}
    for label, place in (("before", False), ("after", True)):
        rep, _, report = repair_model(left, ds, RepairSettings(skull=SkullSettings(place_condyle=place)), skull=hu)
        reps[label] = (rep, report["plane"], condyle_centre(rep, report["plane"], side))
    plane = reps["after"][1]
    sk = plane.get("skull") or {}
    if not sk.get("used"):
        raise SystemExit(f"pt_{pt}: the skull was not used ({sk.get('reason')})")
    exp = np.asarray(sk["fossa"]["expected_condyle_mm"], float)
    pc = sk.get("placement") or {}
    pts, _ = skull_surface(hu, left)
    fig, axes = plt.subplots(1, 3, figsize=(20, 7))
    for ax, (i, j, k, title) in zip(axes[:2], ((1, 2, 0, f"side, the {side} joint: 10 mm slab in x (y P, z S)"),
                                               (0, 2, 1, f"front, the {side} joint: 10 mm slab in y (x L, z S)"))):
        zoom = lambda x: _slab(x, exp, k) & (np.linalg.norm(x - exp, axis=1) < 35)   # noqa: E731
        ax.scatter(*pts[zoom(pts)][:, [i, j]].T, s=8, c="0.3", label="skull (300 HU, mandible left out)")
        cs = trimesh.sample.sample_surface(cmesh, 150000, seed=0)[0]
        cv = cs[zoom(cs)]
        ax.scatter(cv[:, i], cv[:, j], s=1, c="tab:blue", alpha=0.25, label="contour (before the half was removed)")
        for label, col in (("before", "tab:orange"), ("after", "tab:red")):
            rep, _, c = reps[label]
            rs_ = trimesh.sample.sample_surface(rep, 150000, seed=1)[0]
            w = rs_[zoom(rs_)]
            ax.scatter(w[:, i], w[:, j], s=1, c=col, alpha=0.5,
                       label=f"repair, condyle {'at the reflection' if label == 'before' else 'bent into the fossa'}")
            if c is not None:
                ax.plot(c[i], c[j], "o", c=col, ms=10, mec="k")
        ax.plot(exp[i], exp[j], "g*", ms=16, mec="k", label="where the fossa puts the condyle")
        ax.plot(truth[i], truth[j], "kx", ms=13, mew=3, label="the contour's condyle")
        ax.set_aspect("equal")
        ax.set_title(title)
    axes[0].legend(loc="lower left", fontsize=7)
    rep1, rep0 = reps["after"][0], reps["before"][0]
    moved = closest_point(rep0, rep1.vertices)[1]
    sc = axes[2].scatter(rep1.vertices[:, 0], rep1.vertices[:, 2], s=1, c=moved, cmap="viridis", vmin=0)
    axes[2].plot(*pa[[0, 2]], "r|", ms=30, mew=3, label="the cut")
    axes[2].set_aspect("equal")
    axes[2].set_title("the repair, front (x L, z S): how far the bend moved it (mm)")
    axes[2].legend(loc="lower left", fontsize=8)
    fig.colorbar(sc, ax=axes[2], shrink=0.7)
    d = {k: (None if v[2] is None else float(np.linalg.norm(v[2] - truth))) for k, v in reps.items()}
    fmt = lambda x: "-" if x is None else f"{x:.1f}"   # noqa: E731
    fig.suptitle(f"OpenKBP pt_{pt}, {side} half removed: the rebuilt condyle {fmt(d['before'])} mm from the contour's at the "
                 f"plane's reflection, {fmt(d['after'])} mm bent into the fossa (applied: {pc.get('applied')}, offset "
                 f"{fmt(pc.get('offset_length_mm'))} mm, bend from {fmt(pc.get('start_mm'))} to {fmt(pc.get('full_mm'))} mm "
                 f"along the surface from the cut; {pc.get('reason') or ''})\nOpenKBP (Babier et al., Med Phys 2021), CTs "
                 "from TCIA", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    print(out, d, {k: pc.get(k) for k in ("applied", "offset_length_mm", "start_mm", "full_mm", "max_gradient", "reason")})


if __name__ == "__main__":
    main(*sys.argv[1:4])
