"""The split Boolean's join (lattice.tpms.boolean_split) on many planes, against the one Boolean.

    python benchmarks/tpms_split_join.py PROSTHESIS.stl [--form skeletal] [--period 3] [--porosity 0.5078]

For each axis and four offsets into the middle column of surface cells, the prosthesis is cut at
the plane (``split_by_plane``), each half minus its surface cells' tiling (the column in both) is
one manifold3d Boolean, and ``lattice._join_halves`` welds the two: printed are whether the seam
closed, edge pairing of the joined mesh, its volume against the one Boolean's, its vertex
components against the one Boolean's, the triangles and manifold3d's status of the joined mesh
(docs/tpms.md, "boolean_split"). The interior cells are not welded on here (the tests do that).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mandible_scaffold.meshqa import read_stl_solid, signed_volume, vertex_components
from mandible_scaffold.scaffold import lattice as L
from mandible_scaffold.scaffold import tpms


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("prosthesis")
    ap.add_argument("--form", default="skeletal", choices=["sheet", "skeletal"])
    ap.add_argument("--period", type=float, default=3.0)
    ap.add_argument("--porosity", type=float, default=0.5078)
    a = ap.parse_args(argv)
    V, F = (np.asarray(x) for x in read_stl_solid(a.prosthesis, "prosthesis"))
    s = L.parse_lattice({"kind": "gyroid", "tpms": {"form": a.form, "period_mm": a.period, "porosity": a.porosity}})
    cell, _ = L._tpms_cell(s)
    origin = 0.5 * (V.min(axis=0) + V.max(axis=0))
    pm = L._to_manifold(V, F)
    cls = L.classify_cells(V, F, origin, a.period, manifold=pm)
    _, cells, _, _ = L._tpms_surface(cell, cls)
    til = tpms.tile_periodic(cell, cells, origin, caps=True)
    whole = pm - L._to_manifold(til.vertices, til.faces)
    Vw, Fw = L._from_manifold(whole)
    vol_w, comp_w = whole.volume(), vertex_components(Fw, len(Vw))[0]
    print("| axis | offset | joined | paired | volume rel. diff | components (one Boolean) | triangles (one "
          "Boolean) | manifold3d | join s |")
    print("| --- " * 9 + "|")
    for ax in range(3):
        for frac in (0.1234, 0.2718, 0.4142, 0.618):
            k = int(np.median(cells[:, ax]))
            c = origin[ax] + a.period * (k - 0.5 + frac)
            hi, lo = pm.split_by_plane(tuple(1.0 if d == ax else 0.0 for d in range(3)), c)
            res = []
            for half, sel in ((lo, cells[:, ax] <= k), (hi, cells[:, ax] >= k)):
                t = tpms.tile_periodic(cell, cells[sel], origin, caps=True)
                res.append(L._from_manifold(half - L._to_manifold(t.vertices, t.faces)))
            t0 = time.perf_counter()
            out = L._join_halves(*res[0], *res[1], ax, c)
            dt = time.perf_counter() - t0
            if out is None:
                print(f"| {'xyz'[ax]} | {frac} | no | | | | | | {dt:.3f} |")
                continue
            Vj, Fj = out
            rel = abs(signed_volume(Vj, Fj) - vol_w) / vol_w
            status = L._to_manifold(Vj, Fj).status().name
            print(f"| {'xyz'[ax]} | {frac} | yes | {L.edges_paired(Fj, len(Vj))} | {rel:.1e} | "
                  f"{vertex_components(Fj, len(Vj))[0]} ({comp_w}) | {len(Fj):,} ({len(Fw):,}) | {status} | {dt:.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
