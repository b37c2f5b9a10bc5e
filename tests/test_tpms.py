"""TPMS lattices (issue #30): periodic unit cell, solved isovalue, tiled exact scaffold."""

import json
from pathlib import Path

import manifold3d as m3d
import numpy as np
import pytest

from mandible_scaffold import tolerances as tol
from mandible_scaffold.config import load_case
from mandible_scaffold.errors import ConfigError
from mandible_scaffold.scaffold import lattice as L
from mandible_scaffold.scaffold import tpms

ROOT = Path(__file__).resolve().parents[1]
FORMS = [(k, f) for k in tpms.KINDS for f in ("sheet", "skeletal")]


@pytest.mark.parametrize("kind,form", FORMS)
def test_cell_tiles_into_a_closed_solid_of_exact_volume(kind, form):
    c = tpms.quadrature_isovalue(kind, form, 0.6)
    cell = tpms.tpms_cell(kind, form, 3.0, c, 0.03)
    assert cell.chord_error_mm <= 0.03
    mask = tpms.well_composed(np.random.default_rng(7).random((4, 4, 4)) < 0.5)
    cells = np.argwhere(mask)
    til = tpms.tile_periodic(cell, cells, np.array([0.3, -1.1, 2.0]))
    assert L.edges_paired(til.faces, len(til.vertices))
    man = L._to_manifold(til.vertices, til.faces)
    assert man.status() == m3d.Error.NoError
    assert man.volume() == pytest.approx(len(cells) * cell.volume, rel=1e-9)


#: The decimated cell has at most this share of the level set's triangles, i.e. 1.8x fewer (measured
#: at 0.03 mm, period 3 mm, 60 %: 0.19 (Schwarz P sheet) to 0.48 (gyroid sheet); docs/tpms.md).
DECIMATED_SHARE_MAX = 0.55


def _self_intersecting_faces(V, F) -> int:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F))
    ms.compute_selection_by_self_intersections_per_face()
    return int(ms.current_mesh().selected_face_number())


@pytest.mark.parametrize("kind,form", FORMS)
def test_decimated_cell_meets_the_tolerance_keeps_its_walls_and_has_fewer_triangles(kind, form):
    c = tpms.quadrature_isovalue(kind, form, 0.6)
    coarse = tpms.tpms_cell(kind, form, 3.0, c, 0.03, False)
    cell = tpms.tpms_cell(kind, form, 3.0, c, 0.03, True)
    assert cell.decimation["applied"], cell.decimation
    assert coarse.decimation is None
    # decimated from a level set at least as fine as the tolerance asks (TPMS_LEVEL_SET_TOL_FRACTION)
    assert cell.divisions >= coarse.divisions
    V, F, _ = tpms._mesh_pore_cell(kind, form, c, 3.0, cell.divisions)
    grid_v, wall_of_face, _, _ = tpms._periodic_map(V, F, 3.0, "test")
    assert cell.triangles_grid == len(F)
    assert (tpms.chord_error(kind, form, c, 3.0, grid_v, F[wall_of_face < 0])
            <= 0.03 * (tol.TPMS_LEVEL_SET_TOL_FRACTION if cell.divisions > coarse.divisions else 1.0))
    # the same ten-point measure, taken again on the decimated surface triangles
    assert tpms.chord_error(kind, form, c, 3.0, cell.verts, cell.core_faces) <= 0.03
    assert len(cell.faces) <= DECIMATED_SHARE_MAX * len(coarse.faces)
    # every vertex is a vertex of the level set's cell (none moved)
    assert np.all(L.match_rows(grid_v, cell.verts) >= 0)
    # opposite walls hold the same polygon, bit for bit
    for ax in range(3):
        lo = cell.verts[cell.verts[:, ax] == -1.5]
        hi = cell.verts[cell.verts[:, ax] == 1.5].copy()
        hi[:, ax] = -1.5
        assert len(lo) == len(hi) and np.all(L.match_rows(lo, hi) >= 0)
    # copies weld into one closed solid of the exact volume, without self-intersections
    mask = tpms.well_composed(np.random.default_rng(3).random((3, 3, 3)) < 0.6)
    til = tpms.tile_periodic(cell, np.argwhere(mask), np.array([0.25, -0.5, 1.0]))
    assert L.edges_paired(til.faces, len(til.vertices))
    man = L._to_manifold(til.vertices, til.faces)
    assert man.volume() == pytest.approx(int(mask.sum()) * cell.volume, rel=1e-9)
    assert _self_intersecting_faces(til.vertices, til.faces) == 0


def test_seam_check_finds_an_open_or_doubled_edge_next_to_the_seam():
    c = tpms.quadrature_isovalue("gyroid", "skeletal", 0.5)
    cell = tpms.tpms_cell("gyroid", "skeletal", 3.0, c, 0.04)
    til = tpms.tile_periodic(cell, np.argwhere(np.ones((2, 2, 2), bool)), np.zeros(3))
    seam = np.zeros(len(til.vertices), bool)
    seam[til.faces[0]] = True
    assert L._seam_paired(til.faces, seam)
    assert not L._seam_paired(til.faces[1:], seam)                       # a hole at the seam
    assert not L._seam_paired(np.concatenate([til.faces, til.faces[:1]]), seam)   # a doubled face


def test_default_chord_tolerance_is_a_share_of_the_period_with_a_floor():
    assert tpms.default_chord_tolerance(10.0) == pytest.approx(tol.TPMS_CHORD_TOL_REL * 10.0)
    assert tpms.default_chord_tolerance(1.0) == tol.TPMS_CHORD_TOL_MIN_MM
    s = L.parse_lattice({"kind": "gyroid", "tpms": {"period_mm": 1.0, "porosity": 0.6}})
    assert tpms.cell_for_settings(s)[0].chord_tolerance_mm == tol.TPMS_CHORD_TOL_MIN_MM


def test_well_composed_removes_edge_and_corner_contacts():
    edge = np.zeros((3, 3, 3), bool)
    edge[0, 0, 0] = edge[1, 1, 0] = True             # touching along an edge only
    out = tpms.well_composed(edge)
    assert out[edge].all() and out[1, 0, 0] and out[0, 1, 0]
    corner = np.zeros((3, 3, 3), bool)
    corner[0, 0, 0] = corner[1, 1, 1] = True         # touching at a corner only
    assert tpms.well_composed(corner)[:2, :2, :2].all()
    ok = np.zeros((3, 3, 3), bool)
    ok[0, 0, 0] = ok[1, 0, 0] = True                 # face neighbours: nothing to add
    assert np.array_equal(tpms.well_composed(ok), ok)


@pytest.mark.parametrize("kind,form,target", [("gyroid", "sheet", 0.6), ("schwarz_p", "skeletal", 0.45),
                                              ("diamond", "sheet", 0.75)])
def test_solved_isovalue_gives_the_porosity_on_the_meshed_cell(kind, form, target):
    res = tpms.solve_isovalue(kind, form, 2.0, target, 0.02)
    cell = tpms.tpms_cell(kind, form, 2.0, res["isovalue"], 0.02)
    assert abs(cell.porosity - target) <= tol.TPMS_POROSITY_SOLVE_TOL
    # the meshed volume is the solid's: a fine midpoint quadrature of the same phase agrees
    assert tpms.quadrature_porosity(kind, form, res["isovalue"], 160) == pytest.approx(target, abs=0.01)


def test_chord_tolerance_is_enforced():
    cell = tpms.tpms_cell("gyroid", "sheet", 3.0, 0.6, 0.012)
    assert cell.chord_error_mm <= 0.012
    coarse = tpms.tpms_cell("gyroid", "sheet", 3.0, 0.6, 0.05)
    assert coarse.divisions < cell.divisions
    with pytest.raises(ConfigError, match="chord error"):
        tpms.tpms_cell("gyroid", "sheet", 3.0, 0.6, 1e-5)


def test_config_needs_one_of_porosity_and_isovalue():
    with pytest.raises(ConfigError, match="exactly one of porosity"):
        L.parse_lattice({"kind": "gyroid", "tpms": {"isovalue": 0.4}})


def test_tpms_scaffold_is_the_exact_boolean_and_hits_the_porosity():
    P = L.bone_like_solid(subdivisions=4)
    settings = {"kind": "schwarz_p", "tpms": {"form": "skeletal", "period_mm": 3.0, "porosity": 0.55}}
    scaffold, negative, rep = L.make_scaffold(P, settings, with_negative=True)
    assert rep["method"].startswith("tiled TPMS unit cell + one Boolean on surface cells")
    assert rep["cells"]["interior"] > 0
    assert scaffold.is_volume and rep["shells"]["solid_kept"] == 1 and rep["fragments_removed"] == 0
    assert abs(rep["porosity_mesh"] - 0.55) <= 0.01
    # the same solid as one plain Boolean of the prosthesis and the whole tiled negative
    plain = L._to_manifold(P.vertices, P.faces) - L._to_manifold(negative.vertices, negative.faces)
    assert scaffold.volume == pytest.approx(plain.volume(), rel=1e-9)


def test_arrays_in_and_out_give_the_trimesh_path_s_scaffold():
    P = L.bone_like_solid(subdivisions=4)
    settings = {"kind": "gyroid", "tpms": {"form": "skeletal", "period_mm": 3.0, "porosity": 0.5}}
    sc, _, rep = L.make_scaffold(P, settings, with_negative=False)
    arr, _, rep2 = L.make_scaffold((P.vertices, P.faces), settings, with_negative=False, as_arrays=True)
    assert isinstance(arr, L.MeshArrays)
    assert np.array_equal(arr.vertices, sc.vertices) and np.array_equal(arr.faces, sc.faces)
    assert rep2["porosity_mesh"] == rep["porosity_mesh"]
    # the prosthesis check: edge pairing, volume, manifold3d status (trimesh's is_volume, not rerun)
    assert "trimesh is_volume" not in rep["checks"]["prosthesis"]["checks"]
    assert rep["checks"]["prosthesis"]["manifold_status"] == "NoError"
    with pytest.raises(L.InputError, match="expected a non-empty triangle mesh"):
        L.make_scaffold((P.vertices, np.zeros((0, 3), int)), settings)
    bad = P.faces.copy()
    bad[0] = bad[0][::-1]                                   # one triangle turned over
    with pytest.raises(L.InputError, match="prosthesis"):
        L.make_scaffold((P.vertices, bad), settings)


def test_a_warm_tpms_process_does_not_import_trimesh_or_scipy_spatial(tmp_path):
    """The bench's whole-process path (stage reader, arrays in and out, cached cell) stays lean:
    trimesh (0.5-0.9 s), scipy.spatial (0.2 s) and scipy.ndimage (0.3 s; the cells are told inside
    or outside by manifold3d's winding number) are not imported (scipy.sparse is, for the shell
    count)."""
    import subprocess
    import sys

    from mandible_scaffold.meshqa import write_mesh

    P = L.bone_like_solid(subdivisions=4)
    stl = tmp_path / "p.stl"
    write_mesh(P, stl)
    code = ("import sys\nfrom mandible_scaffold.meshqa import read_stl_solid\n"
            "from mandible_scaffold.scaffold import lattice as L\n"
            "s = {'kind': 'gyroid', 'tpms': {'form': 'skeletal', 'period_mm': 3.0, 'porosity': None, 'isovalue': 0.1}}\n"
            f"sc, _, rep = L.make_scaffold(read_stl_solid({str(stl)!r}, 'scaffold'), s, with_negative=False, "
            "as_arrays=True)\n"
            "print(rep['unit_cell']['isovalue_solve']['cache']['status'], len(sc.faces), "
            "*[m for m in ('trimesh', 'scipy.spatial', 'scipy.ndimage') if m in sys.modules])\n")
    env = {**__import__("os").environ, "MANDIBLE_SCAFFOLD_CELL_CACHE": str(tmp_path / "cells")}
    out = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
           for _ in range(2)]
    assert all(o.returncode == 0 for o in out), out[-1].stderr
    cold, warm = (o.stdout.split() for o in out)
    assert cold[0] == "miss" and warm[0] == "hit" and cold[1] == warm[1]
    assert warm[2:] == [], warm        # nothing heavy imported on the warm path


@pytest.fixture(scope="module")
def sample_prosthesis(tmp_path_factory):
    """The phantom_left prosthesis (phantom_left_gyroid has the same anatomy, defect and planes):
    the working tree's when built, else the CI variant of phantom_left_gyroid run by Snakemake up to
    prosthesis.stl in a fresh project (as the regression tests run the sample cases)."""
    built = ROOT / "results" / "phantom_left" / "prosthesis.stl"
    if built.exists() and (built.parent / "prosthesis.qa.json").exists():
        return built
    import subprocess
    import sys

    import yaml

    from mandible_scaffold.workflow import regression as reg

    project = reg.prepare_project(tmp_path_factory.mktemp("gyroid_case") / "project", ROOT)
    case = reg.ci_case("phantom_left_gyroid", ROOT)
    (project / "study.yaml").write_text(yaml.safe_dump({"cases": [case]}, sort_keys=False))
    target = f"results/{case['case']['id']}/prosthesis.stl"
    proc = subprocess.run([sys.executable, "-m", "snakemake", target, "--cores", "2", "--configfile", "study.yaml"],
                          cwd=project, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, f"snakemake {target} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return project / target


def test_sample_case_gyroid_scaffold_stage(tmp_path, sample_prosthesis):
    """phantom_left_gyroid: the scaffold, export and metrics stages on the sample's prosthesis."""
    prosthesis = sample_prosthesis
    from mandible_scaffold.workflow.pipeline import run_export, run_scaffold

    cfg = load_case(ROOT / "config" / "cases" / "phantom_left_gyroid.yaml")
    qa = run_scaffold(cfg.lattice, prosthesis, tmp_path / "negative.npz", tmp_path / "scaffold.stl",
                      tmp_path / "scaffold.qa.json", mem_mb=4000, out_arrays=tmp_path / "scaffold.mesh.npz")
    import json

    rep = json.loads((tmp_path / "scaffold.qa.json").read_text())["report"]
    assert abs(rep["porosity_mesh"] - 0.6) <= 0.01
    assert rep["shells"]["solid_kept"] == 1 and rep["unit_cell"]["chord_error_mm"] <= tpms.default_chord_tolerance(3.0)
    assert qa["n_faces"] > 0
    run_export("phantom_left_gyroid", tmp_path / "scaffold.stl", prosthesis, tmp_path / "print",
               tmp_path / "scaffold.3mf", tmp_path / "scaffold.qa.json", tmp_path / "scaffold.mesh.npz")
    assert (tmp_path / "scaffold.3mf").stat().st_size > 0
    from mandible_scaffold.workflow.pipeline import run_metrics

    src = prosthesis.parent
    metrics = run_metrics("phantom_left_gyroid", cfg.lattice, cfg.fabrication,
                          {"prosthesis_qa": str(src / "prosthesis.qa.json"),
                           "scaffold_qa": str(tmp_path / "scaffold.qa.json")}, tmp_path / "metrics.json")
    por = metrics["porosity"]
    assert por["theoretical_cell"]["value"] == pytest.approx(0.6, abs=tol.TPMS_POROSITY_SOLVE_TOL)
    assert abs(por["practical"]["value"] - 0.6) <= 0.01


def test_graded_porosity_follows_the_distance_from_the_cut_faces():
    """Graded sheet gyroid on a small sample solid between two cut faces (x = -14 and x = +14 mm):
    continuous level set, one shell, band porosities (exact, by planes) track p(d)."""
    P = L.bone_like_solid(size_mm=(30.0, 16.0, 12.0), subdivisions=4)
    planes = [{"point": [-14.0, 0, 0], "normal": [1, 0, 0]}, {"point": [14.0, 0, 0], "normal": [-1, 0, 0]}]
    settings = {"kind": "gyroid", "tpms": {"form": "sheet", "period_mm": 3.0, "porosity": None,
                                           "chord_tolerance_mm": 0.04,
                                           "grading": {"planes": planes, "porosity_near": 0.4,
                                                       "porosity_far": 0.75, "ramp_mm": 8.0}}}
    scaffold, _, rep = L.make_scaffold(P, settings, with_negative=False)
    assert scaffold.is_volume and rep["shells"]["solid_kept"] == 1
    assert rep["unit_cell"]["chord_error_mm"] <= 0.04 and not rep["warnings"]
    bands = rep["porosity_map"]
    assert bands[0]["porosity_design"] < 0.45 and bands[-1]["porosity_design"] == pytest.approx(0.75)
    mesh = [b["porosity_mesh"] for b in bands]
    assert mesh[-1] - mesh[0] > 0.2                  # open in the core, dense at the stumps
    for b in bands:
        assert abs(b["porosity_mesh"] - b["porosity_design"]) < 0.06


@pytest.mark.parametrize("kind,form,period,decimate", [("gyroid", "sheet", 1.0, True), ("diamond", "sheet", 1.0, True),
                                                       ("schwarz_p", "skeletal", 3.0, True),
                                                       ("gyroid", "skeletal", 3.0, False)])
def test_cell_triangle_estimate_is_not_below_the_meshed_cell(kind, form, period, decimate):
    # the scaffold rule asks its memory from this estimate before any cell is meshed: below the
    # cell's count, a cluster job would be given too little (diamond sheet 1 mm: 1,138 of 1,200)
    s = L.parse_lattice({"kind": kind, "tpms": {"form": form, "period_mm": period, "porosity": 0.6,
                                                "decimate": decimate}})
    est = tpms.estimate_cell_triangles(s)
    n = len(tpms.cell_for_settings(s)[0].faces)
    # and not far above it (the level set's K is one envelope of all kinds: 2.6x for this one)
    assert n <= est <= (1.5 if decimate else 3.0) * n


def test_scaffold_memory_ask_follows_the_tpms_period_and_keeps_the_cartesian_formula():
    from mandible_scaffold.workflow.snakemake_glue import Study

    base = load_case(ROOT / "config" / "cases" / "phantom_left_gyroid.yaml")

    def ask(lattice: dict) -> int:
        return Study({"c": base.model_copy(update={"lattice": L.parse_lattice(lattice)})}).scaffold_mem_mb("c")

    gyroid = {"kind": "gyroid", "tpms": {"form": "sheet", "period_mm": 3.0, "porosity": 0.6}}
    fine = {"kind": "gyroid", "tpms": {"form": "sheet", "period_mm": 1.5, "porosity": 0.6}}
    finest = {"kind": "gyroid", "tpms": {"form": "sheet", "period_mm": 1.0, "porosity": 0.6}}
    a3, a15, a1 = ask(gyroid), ask(fine), ask(finest)
    assert 4000 < a3 < a15 < a1 <= 16000
    # the period, not spacing_mm, sets it: the TPMS ask does not move with the unused spacing_mm
    assert ask({**gyroid, "spacing_mm": 1.0, "radius_mm": 0.25}) == a3
    # a finer chord tolerance means more triangles per cell, so more memory
    assert ask({"kind": "gyroid", "tpms": {"form": "sheet", "period_mm": 3.0, "porosity": 0.6,
                                           "chord_tolerance_mm": 0.01}}) > a3
    # Cartesian: base + planning volume x cells per cm^3 x 12 segments triangles x bytes each
    for r, t, n in [(1.0, 3.0, 32), (0.25, 1.0, 16), (0.2, 0.6, 16)]:
        want = int(min(tol.SCAFFOLD_MEM_BASE_MB + tol.SCAFFOLD_MEM_PLANNING_VOLUME_CM3 * (1000.0 / t ** 3) * 12 * n
                       * tol.SCAFFOLD_MEM_BYTES_PER_TRIANGLE / 1e6, tol.SCAFFOLD_MEM_MAX_MB))
        assert ask({"kind": "cartesian", "radius_mm": r, "spacing_mm": t, "segments": n}) == want


def test_scaffold_memory_ask_reads_the_prosthesis_volume_once_it_exists(tmp_path):
    # Snakemake calls the resource again before the job runs, with the prosthesis built: the ask then
    # follows the part (a 13.6 cm^3 part at a 1 mm period must not ask the 16 GB cap a laptop lacks)
    from mandible_scaffold.workflow.snakemake_glue import Study

    base = load_case(ROOT / "config" / "cases" / "phantom_left_gyroid.yaml")
    lattice = L.parse_lattice({"kind": "gyroid", "tpms": {"form": "sheet", "period_mm": 1.0, "porosity": 0.6}})
    study = Study({"c": base.model_copy(update={"lattice": lattice})})
    stl = tmp_path / "prosthesis.stl"
    planned = study.scaffold_mem_mb("c", stl)             # no QA record yet: the planning volume
    assert planned == study.scaffold_mem_mb("c")
    sizes = {}
    for cm3 in (5.0, 13.6, 27.2):
        (tmp_path / "prosthesis.qa.json").write_text(json.dumps({"volume_mm3": cm3 * 1000.0}))
        sizes[cm3] = study.scaffold_mem_mb("c", stl)
    extra = {k: v - tol.SCAFFOLD_MEM_BASE_MB for k, v in sizes.items()}
    assert extra[27.2] == pytest.approx(2 * extra[13.6], rel=1e-3)   # linear in the part's volume
    assert sizes[5.0] < sizes[13.6] < planned
    (tmp_path / "prosthesis.qa.json").write_text("{not json")           # unreadable: the planning figure
    assert study.scaffold_mem_mb("c", stl) == planned


def test_boolean_in_a_worker_thread_is_the_serial_one_and_hands_back_its_errors():
    """The Boolean of the surface cells runs in a worker (:class:`lattice._BooleanJob`): the same
    arrays as the serial call, the negative's check failure raised in the caller, and a refusal in
    the caller cancels and joins the worker (no thread left behind)."""
    import threading

    P = L.bone_like_solid(subdivisions=4)
    s = L.parse_lattice({"kind": "gyroid", "tpms": {"form": "skeletal", "period_mm": 3.0, "porosity": 0.5}})
    cell, _ = L._tpms_cell(s)
    origin = P.vertices.mean(axis=0)
    grid = L.surface_cell_grid(P.vertices, P.faces, origin, 3.0)
    _, surf_cells, _, _ = L._tpms_surface(cell, grid)
    til = tpms.tile_periodic(cell, surf_cells, origin, caps=True)
    pm = L._to_manifold(P.vertices, P.faces)
    serial = L._subtract_surface_cells(pm, til, "negative", "p", L._Laps())
    with L._BooleanJob(pm, til, "negative", "p") as job:
        threaded = job.result()
    assert all(np.array_equal(a, b) for a, b in zip(serial[:2], threaded[:2]))
    assert serial[2] == threaded[2] and serial[3] == threaded[3]
    bad = tpms.PeriodicTiling(vertices=til.vertices, faces=til.faces[1:], cell_of_face=til.cell_of_face[1:],
                              cap_wall=til.cap_wall[1:])        # one triangle missing: an open negative
    with pytest.raises(L.QAError, match="manifold3d refuses the mesh"):
        with L._BooleanJob(pm, bad, "negative", "p") as job:
            job.result()
    before = threading.active_count()
    with pytest.raises(ConfigError, match="max_triangles"):
        with L._BooleanJob(pm, til, "negative", "p"):
            raise ConfigError("lattice.max_triangles refused (raised while the Boolean runs)")
    assert threading.active_count() == before



def test_boolean_split_in_two_halves_joins_into_the_same_solid(monkeypatch):
    """``boolean_split``: the surface cells' Boolean as two halves cut by a plane inside a column,
    joined exactly: closed and oriented, one shell, the single Boolean's volume to 1e-9; a seam
    that does not close falls back to the one Boolean (same scaffold as without the option)."""
    P = L.bone_like_solid(subdivisions=4)
    base = {"kind": "gyroid", "tpms": {"form": "skeletal", "period_mm": 3.0, "porosity": 0.5}}
    split = {"kind": "gyroid", "tpms": {**base["tpms"], "boolean_split": True}}
    one, _, rep1 = L.make_scaffold(P, base, with_negative=False)
    two, _, rep2 = L.make_scaffold(P, split, with_negative=False)
    rec = rep2["checks"]["boolean_result"]["split"]
    assert rep1["checks"]["boolean_result"]["split"] is None
    assert isinstance(rec, dict) and min(rec["cells"]) > 0.25 * sum(rec["cells"]), rec
    assert two.is_volume and L.edges_paired(two.faces, len(two.vertices))
    assert rep2["shells"]["solid_kept"] == 1 and rep2["fragments_removed"] == rep1["fragments_removed"]
    assert two.volume == pytest.approx(one.volume, rel=1e-9)
    assert L._to_manifold(two.vertices, two.faces).status() == m3d.Error.NoError
    assert len(one.faces) <= len(two.faces) <= 1.03 * len(one.faces)
    assert rep2["method"] == rep1["method"]            # the interior cells welded on as before
    # a seam that does not close: the one Boolean, on the split's cell set
    monkeypatch.setattr(L, "_join_halves", lambda *a: None)
    back, _, rep3 = L.make_scaffold(P, split, with_negative=False)
    assert rep3["checks"]["boolean_result"]["split"].startswith("tried")
    assert back.volume == pytest.approx(one.volume, rel=1e-9) and back.is_volume
