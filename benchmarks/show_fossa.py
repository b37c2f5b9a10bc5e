"""Render the fossa match of one OpenKBP CT with a half removed (issue #28): the skull surface near
both joints, the intact side's fossa template reflected by the bone left's plane (before) and
registered onto the other side (after), the intact condyle, where the fossa puts the lost one, and the
contour's condyle there. The contour, less the removed half, is the segmentation (as in
eval_half_removed.py's mask chain).

Data: OpenKBP (A. Babier et al., Medical Physics 48:5549-5561, 2021; CTs from TCIA).

Usage:  python benchmarks/show_fossa.py CASE_NUMBER SIDE OUT.png     (e.g. 12 left out.png)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import eval_half_removed as ev  # noqa: E402
from mandible_scaffold.config import DefectSettings, SkullSettings  # noqa: E402
from mandible_scaffold.ct.readers import read_volume_file  # noqa: E402
from mandible_scaffold.repair.defect import build_region  # noqa: E402
from mandible_scaffold.repair.posture import condyle_centre  # noqa: E402
from mandible_scaffold.repair.skull import _apply, match_fossa, skull_surface  # noqa: E402
from mandible_scaffold.repair.symmetry import find_symmetry_plane  # noqa: E402
from mandible_scaffold.segmentation.surface import mask_to_mesh  # noqa: E402


def main(pt: str, side: str, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = str(ev.DATA / f"train-pats_pt_{pt}_ct.nii.gz")
    ct, lab = read_volume_file(f), read_volume_file(f.replace("_ct.nii", "_mandible.nii"))
    contour = lab.data > 0
    cmesh = mask_to_mesh(lab.with_data(contour))
    P0 = find_symmetry_plane(cmesh)
    sign = 1.0 if side == "left" else -1.0
    other = "right" if side == "left" else "left"
    defect, pa, into = ev.half_cut(cmesh, P0, sign)
    truth = condyle_centre(cmesh, P0, side)
    hu, _, gone = ev.remove_half(ct, contour, P0, pa, into, sign)
    left = ev.largest_shell(mask_to_mesh(lab.with_data(contour & ~gone)))
    region = build_region(left, DefectSettings(**defect), None)
    plane0 = find_symmetry_plane(left, exclude=region)
    c = condyle_centre(left, plane0, other)
    s = SkullSettings()
    pts, nrm = skull_surface(hu, left, s.iso_hu, s.clearance_mm)
    fo = match_fossa(pts, nrm, plane0, c, s)
    tmpl = pts[np.linalg.norm(pts - c, axis=1) < s.template_radius_mm]
    before = _apply(plane0["transform"], tmpl)
    after = _apply(fo["fit_transform"], before)
    exp, ref = np.asarray(fo["expected_condyle_mm"]), np.asarray(fo["reflected_condyle_mm"])
    fig, axes = plt.subplots(1, 3, figsize=(18, 6.5))
    views = ((0, 2, "front, both joints (x L, z S)", None), (1, 2, f"side, the {side} joint (y P, z S)", exp),
             (0, 1, f"top, the {side} joint (x L, y P)", exp))
    for ax, (i, j, title, zoom) in zip(axes, views):
        near = np.linalg.norm(pts - (zoom if zoom is not None else pts.mean(0)), axis=1) < (35 if zoom is not None else 1e9)
        ax.scatter(pts[near, i], pts[near, j], s=1, c="0.7", label="skull surface (300 HU, mandible left out)")
        v = left.vertices[::2]
        keep = np.linalg.norm(v - (zoom if zoom is not None else v.mean(0)), axis=1) < (35 if zoom is not None else 1e9)
        ax.scatter(v[keep, i], v[keep, j], s=1, c="tab:blue", alpha=0.3, label="bone left (contour)")
        ax.scatter(before[:, i], before[:, j], s=2, c="tab:red", alpha=0.5, label="intact fossa reflected (bone plane)")
        ax.scatter(after[:, i], after[:, j], s=2, c="tab:green", alpha=0.6, label="... registered to this side")
        ax.plot(*c[[i, j]], "bs", ms=9, label=f"intact ({other}) condyle")
        ax.plot(*ref[[i, j]], "r^", ms=10, mec="k", label="its reflection (bone plane)")
        ax.plot(*exp[[i, j]], "go", ms=10, mec="k", label="where the fossa puts it")
        ax.plot(*truth[[i, j]], "kx", ms=12, mew=3, label=f"contour's {side} condyle")
        ax.set_aspect("equal")
        ax.set_title(title)
    axes[0].legend(loc="lower left", fontsize=7, markerscale=2)
    fig.suptitle(f"OpenKBP pt_{pt}, {side} half removed: reflection {np.linalg.norm(ref - truth):.1f} mm from the contour's "
                 f"condyle, the fossa's {np.linalg.norm(exp - truth):.1f} mm (fit RMS {fo['rms_mm']:.1f} mm, shift "
                 f"{fo['shift_mm']:.1f} mm). OpenKBP (Babier et al., Med Phys 2021), CTs from TCIA")
    fig.tight_layout()
    fig.savefig(out, dpi=80)


if __name__ == "__main__":
    main(*sys.argv[1:4])
