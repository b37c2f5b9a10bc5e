"""TPMS scaffold (issue #30) against PyScaffolder at the same period and porosity, whole process.

    python benchmarks/bench_tpms.py PROSTHESIS.stl --pyscaffolder-python /tmp/pysc_venv/bin/python \
        [--period 3] [--grid 100] [--form skeletal] [--chord-tolerance MM [MM ...]] [--boolean-split]
        [--out /tmp/bench_tpms]
    python benchmarks/bench_tpms.py --cells [--porosity 0.6]     # triangles per unit cell, docs/tpms.md

``--cells``: for every kind and form at periods 3 and 1 mm, the default chord tolerance and the
isovalue solved for the porosity, the level set's cell against the decimated one (grid steps,
triangles, factor, chord error, porosity, seconds), as a markdown table.

PyScaffolder (pip install PyScaffolder==1.5.4) goes into a separate venv: it is not a dependency.
Each tool runs in its own process (wall time and peak RSS of the process, /usr/bin/time -v style
via os.wait4); PyScaffolder first, at its default isolevel, then this project's gyroid at the
porosity PyScaffolder reports, twice per ``--chord-tolerance`` (mm; default: the project's default,
max(0.006 a, 0.02 mm)): with an empty unit-cell cache (``cold``: the cell is solved and stored) and
again with it filled (``warm``: the cell is read, as every later case of a study does), each against
the same PyScaffolder run. This project's process is the scaffold stage's library path:
``meshqa.read_stl_solid`` (the stage's reader) and ``lattice.make_scaffold`` with the same checks
(``check_result`` on), its scaffold returned as arrays (``as_arrays``), so trimesh is not imported;
PyScaffolder's script reads the STL with trimesh (its binding takes arrays). Surface error is measured the same way on both meshes: ten fixed
barycentric points per triangle (of 100 000 triangles drawn with a fixed seed) farther than 0.3 mm
from the prosthesis surface (the TPMS
surface, not the part's skin), first-order distance |g - c| / |grad g| to the gyroid; for
PyScaffolder the phase (offset) and isovalue c that fit its mesh best are searched (in its favour).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PYSC = r'''
import sys, time
t0 = time.perf_counter()
import math, numpy as np, trimesh, PyScaffolder as ps
t1 = time.perf_counter()
m = trimesh.load(sys.argv[1]); p = ps.Parameter(); p.surface_name = "gyroid"
p.coff = 2 * math.pi / float(sys.argv[2]); p.grid_size = int(sys.argv[3])
t2 = time.perf_counter()
r = ps.generate_scaffold(np.asarray(m.vertices, float), np.asarray(m.faces, np.int32), p)
t3 = time.perf_counter()
np.savez(sys.argv[4], v=np.asarray(r.v), f=np.asarray(r.f), porosity=r.porosity,
         process_s=np.array([t1 - t0, t2 - t1, t3 - t2]))
'''

OURS = r'''
import sys, time
t0 = time.perf_counter()
import json, numpy as np
from mandible_scaffold.meshqa import read_stl_solid
from mandible_scaffold.scaffold import lattice as L
t1 = time.perf_counter()
m = read_stl_solid(sys.argv[1], "scaffold")          # the scaffold stage's reader (pipeline.run_scaffold)
t2 = time.perf_counter()
s = {"kind": "gyroid", "tpms": {"form": sys.argv[3], "period_mm": float(sys.argv[2]), "porosity": float(sys.argv[4])}}
if sys.argv[6] != "default":
    s["tpms"]["chord_tolerance_mm"] = float(sys.argv[6])
s["tpms"]["boolean_split"] = sys.argv[7] == "split"
sc, _, rep = L.make_scaffold(m, s, with_negative=False, as_arrays=True)
rep["process_s"] = {"imports": round(t1 - t0, 4), "read_stl": round(t2 - t1, 4),
                    "make_scaffold": round(time.perf_counter() - t2, 4)}
rep["boolean_split"] = {k: rep["checks"]["boolean_result"].get(k) for k in ("split", "timings_s")}
rep["modules_imported"] = sorted(k for k in ("trimesh", "scipy.ndimage", "scipy.spatial", "scipy.sparse", "pymeshlab")
                                 if k in sys.modules)
np.savez(sys.argv[5], v=sc.vertices, f=sc.faces, c=rep["unit_cell"]["isovalue"], origin=rep["origin_lattice_mm"],
         form=sys.argv[3], report=json.dumps({k: rep[k] for k in ("method", "porosity_mesh", "shells", "timings_s",
                                                                   "unit_cell", "cells", "memory_estimate",
                                                                   "process_s", "modules_imported",
                                                                   "boolean_split")}))
'''


def run(cmd: list[str], env: dict | None = None) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=None if env is None else {**os.environ, **env})
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{cmd[0]} failed ({status})")
    # CPU time (user + system) of the process: less inflated by other processes' load than wall time
    return {"wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
            "peak_mb": round(usage.ru_maxrss / 1024)}


def surface_error(prosthesis, npz: Path, period: float) -> dict:
    import trimesh
    from scipy.spatial import cKDTree

    from mandible_scaffold.scaffold import tpms

    z = np.load(npz)
    V, F = z["v"], z["f"].astype(np.int64)
    pts, _ = trimesh.sample.sample_surface(prosthesis, 400_000, seed=0)
    # the same random 100 000 triangles' worth of each mesh (fixed seed), not all: the figures are
    # medians and percentiles of millions of points either way
    pick = np.random.default_rng(0).choice(len(F), size=min(len(F), 100_000), replace=False)
    T = V[F[pick]]
    keep = cKDTree(pts).query(T.mean(axis=1))[0] > 0.3
    w = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [2, 1, 0], [0, 2, 1],
                  [1, 0, 2]], float)
    w /= w.sum(axis=1, keepdims=True)
    S = np.einsum("sj,fjk->fsk", w, T[keep]).reshape(-1, 3)
    ours = "origin" in z
    offsets = [np.asarray(z["origin"], float)] if ours else [np.zeros(3), V.min(axis=0), prosthesis.bounds[0],
                                                              prosthesis.bounds.mean(axis=0)]
    forms = [str(z["form"]) if "form" in z else "skeletal"] if ours else ["sheet", "skeletal"]
    best = None
    for off in offsets:
        g = tpms.implicit("gyroid", S - off, period)
        grad = np.linalg.norm(tpms.gradient("gyroid", S - off, period), axis=1)
        for form in forms:
            vals = np.abs(g) if form == "sheet" else g
            c = float(z["c"]) if ours else float(np.median(vals))
            e = np.abs(vals - c) / np.maximum(grad, 1e-9)
            rec = {"median_mm": float(np.median(e)), "p99_mm": float(np.percentile(e, 99)), "max_mm": float(e.max()),
                   "form": form, "offset_mm": off.round(4).tolist(), "isovalue": c}
            if best is None or rec["median_mm"] < best["median_mm"]:
                best = rec
    return {"triangles": int(len(F)), "triangles_sampled": int(len(pick)), "triangles_measured": int(keep.sum()),
            **best}


def cell_table(porosity: float, periods=(3.0, 1.0)) -> None:
    """Print the level-set and the decimated unit cell of every kind and form (docs/tpms.md)."""
    from mandible_scaffold.scaffold import tpms

    print("| period | kind | form | tolerance (um) | steps | level set | decimated | factor | chord error (um) | "
          "porosity | s |")
    print("| --- " * 11 + "|")
    for a in periods:
        for kind in tpms.KINDS:
            for form in ("sheet", "skeletal"):
                ct = tpms.default_chord_tolerance(a)
                t0 = time.perf_counter()
                cell, _ = tpms._cell_for(kind, form, a, porosity, None, ct, True)
                dt = time.perf_counter() - t0
                print(f"| {a:g} | {kind} | {form} | {ct * 1e3:.0f} | {cell.divisions} | {cell.triangles_grid:,} | "
                      f"{len(cell.faces):,} | {cell.triangles_grid / len(cell.faces):.2f} | "
                      f"{cell.chord_error_mm * 1e3:.2f} | {cell.porosity:.4f} | {dt:.2f} |", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("prosthesis", nargs="?")
    ap.add_argument("--pyscaffolder-python")
    ap.add_argument("--cells", action="store_true", help="only the unit-cell table (no PyScaffolder)")
    ap.add_argument("--porosity", type=float, default=0.6, help="target porosity of --cells")
    ap.add_argument("--period", type=float, default=3.0)
    ap.add_argument("--grid", type=int, default=100)
    ap.add_argument("--form", default="skeletal", choices=["sheet", "skeletal"])
    ap.add_argument("--chord-tolerance", type=float, nargs="+", default=[None], metavar="MM",
                    help="lattice.tpms.chord_tolerance_mm of this project's runs, one run each "
                         "(default: the project's default)")
    ap.add_argument("--boolean-split", action="store_true",
                    help="also run each tolerance with lattice.tpms.boolean_split: true (two halves on two threads)")
    ap.add_argument("--out", default=tempfile.mkdtemp(prefix="bench_tpms_"))
    a = ap.parse_args(argv)
    if a.cells:
        return cell_table(a.porosity)
    if not a.prosthesis or not a.pyscaffolder_python:
        ap.error("PROSTHESIS and --pyscaffolder-python are needed (or --cells)")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    import trimesh

    prosthesis = trimesh.load(a.prosthesis)
    res = {"prosthesis_volume_mm3": float(prosthesis.volume), "period_mm": a.period}
    res["pyscaffolder"] = run([a.pyscaffolder_python, "-c", PYSC, a.prosthesis, str(a.period), str(a.grid),
                               str(out / "pysc.npz")])
    porosity = float(np.load(out / "pysc.npz")["porosity"])
    ps_s = np.load(out / "pysc.npz")["process_s"].round(4).tolist()
    res["pyscaffolder"].update(grid=a.grid, porosity_own=porosity,
                               process_s={"imports": ps_s[0], "read_stl": ps_s[1], "generate_scaffold": ps_s[2]})
    res["pyscaffolder"]["surface_error"] = surface_error(prosthesis, out / "pysc.npz", a.period)
    res["ours"] = []
    for ct, split in [(ct, sp) for ct in a.chord_tolerance for sp in ((False, True) if a.boolean_split else (False,))]:
        tag = "default" if ct is None else f"{ct:g}"
        # the unit-cell cache (scaffold/cell_cache.py) in a fresh folder: the first run solves and
        # stores the cell (cold), the second reads it (warm), as every later case of a study does
        cache = Path(tempfile.mkdtemp(prefix=f"cells_{tag}_", dir=out))
        for state in ("cold", "warm"):
            npz = out / ((f"ours_{state}" if ct is None else f"ours_ct{tag}_{state}") + ("_split" if split else "")
                         + ".npz")
            r = run([sys.executable, "-c", OURS, a.prosthesis, str(a.period), a.form, str(porosity), str(npz), tag,
                     "split" if split else "one"], env={"MANDIBLE_SCAFFOLD_CELL_CACHE": str(cache)})
            r["cache"] = state
            r["boolean_split"] = split
            r["report"] = json.loads(str(np.load(npz)["report"]))
            r["cache_status"] = r["report"]["unit_cell"]["isovalue_solve"].get("cache", {}).get("status")
            r["chord_tolerance_mm"] = r["report"]["unit_cell"].get("chord_tolerance_mm", ct)
            r["surface_error"] = surface_error(prosthesis, npz, a.period)
            r["speedup_whole_process"] = round(res["pyscaffolder"]["wall_s"] / r["wall_s"], 2)
            r["speedup_cpu"] = round(res["pyscaffolder"]["cpu_s"] / r["cpu_s"], 2)
            res["ours"].append(r)
            print(json.dumps({k: r[k] for k in ("chord_tolerance_mm", "boolean_split", "cache", "cache_status",
                                                "wall_s", "peak_mb",
                                                "speedup_whole_process", "surface_error")}), flush=True)
    print(json.dumps(res, indent=1))
    (out / "bench_tpms.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
