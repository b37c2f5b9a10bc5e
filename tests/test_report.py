"""Case reports and the study summary on synthetic artefacts (trimesh primitives, fake
metrics / QA / plane JSON, a fake benchmark TSV): the right figures, not blank, a
self-contained index.html, and a study CSV with one row per case, failed cases included."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from matplotlib.image import imread

from mandible_scaffold.report import case_report as report
from mandible_scaffold.meshqa import mesh_qa, write_json, write_mesh
from mandible_scaffold.ct.volume import Volume, affine_from, save_volume

HEADER = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"


def _scaffold(box: trimesh.Trimesh, r: float = 0.8, t: float = 3.0) -> trimesh.Trimesh:
    """The box minus three orthogonal families of cylinders (a small Cartesian lattice)."""
    lo, hi = box.bounds
    cyls = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        for u in np.arange(lo[a] + t / 2, hi[a], t):
            for v in np.arange(lo[b] + t / 2, hi[b], t):
                c = trimesh.creation.cylinder(radius=r, height=60, sections=10)
                if axis != 2:
                    c.apply_transform(trimesh.transformations.rotation_matrix(
                        np.pi / 2, (0, 1, 0) if axis == 0 else (1, 0, 0)))
                centre = np.array(box.centroid)
                centre[a], centre[b] = u, v
                c.apply_translation(centre - np.asarray(c.bounds).mean(axis=0))
                cyls.append(c)
    return trimesh.boolean.difference([box, trimesh.boolean.union(cyls, engine="manifold")], engine="manifold")


def make_case(case_dir: Path, with_ct: bool = True, stages=("original", "mirror", "repair", "prosthesis",
                                                             "scaffold"), metrics: dict | None = None) -> dict:
    case_dir.mkdir(parents=True, exist_ok=True)
    arch = trimesh.creation.annulus(r_min=30, r_max=40, height=20, sections=48)
    pros = trimesh.creation.box(extents=(9, 9, 12))
    pros.apply_translation((35, 0, 0))
    meshes = {"original": arch, "mirror": arch.copy().apply_scale((-1, 1, 1)),
              "repair": trimesh.creation.annulus(r_min=30, r_max=41, height=20, sections=48),
              "prosthesis": pros}
    if "scaffold" in stages:
        meshes["scaffold"] = _scaffold(pros)
    for name in stages:
        write_mesh(meshes[name], case_dir / f"{name}.stl")
        write_json(mesh_qa(meshes[name]), case_dir / f"{name}.qa.json")
    if metrics is None and "scaffold" in stages:
        vp, vs = meshes["prosthesis"].volume, meshes["scaffold"].volume
        metrics = {"porosity": {"theoretical_paper": 0.6994, "theoretical_exact": 0.6282,
                                "theoretical_polygonal": None, "practical": (vp - vs) / vp},
                   "repair": {"mean_distance_mm": 0.42, "hausdorff_mm": 2.5}}
    if metrics is not None:
        write_json(metrics, case_dir / "metrics.json")
    write_json({"point": [0.1, 0, 0], "normal": [1, 0.01, 0], "rms_asymmetry_mm": 0.31, "confidence": 0.93},
               case_dir / "plane.json")
    write_json({"method": "threshold", "voxels": 12345, "volume_mm3": 40000.0}, case_dir / "segmentation.json")
    if with_ct:
        shape, origin = (100, 100, 24), (-50.0, -50.0, -12.0)
        xyz = np.indices(shape).reshape(3, -1).T + np.array(origin)
        rr = np.hypot(xyz[:, 0], xyz[:, 1])
        mask = ((rr > 30) & (rr < 40) & (np.abs(xyz[:, 2]) < 10)).reshape(shape)
        ct = np.where(mask, 1200, -50).astype(np.int16)
        aff = affine_from((1.0, 1.0, 1.0), origin)
        save_volume(case_dir / "ct.nrrd", Volume(ct, aff))
        save_volume(case_dir / "mandible_mask.nrrd", Volume(mask.astype(np.uint8), aff))
    return report.existing_artefacts(case_dir)


def _not_blank(path: Path) -> None:
    img = imread(str(path))[..., :3]
    assert img.shape[0] >= 300 and img.shape[1] >= 300, path
    non_white = np.mean(np.any(img < 0.9, axis=2))
    assert non_white > 0.02, f"{path} is (almost) blank: {non_white:.3f} of the pixels drawn"
    assert np.std(img) > 0.05, path


@pytest.fixture(scope="module")
def full_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    case_dir = root / "results" / "p1"
    artefacts = make_case(case_dir)
    logs = root / "logs" / "p1"
    logs.mkdir(parents=True)
    (logs / "segment.benchmark.tsv").write_text(HEADER + "12.5\t0:00:12\t812.3\t1500\t700\t710\t0\t1\t95\t11.8\n")
    (logs / "reconstruct.benchmark.tsv").write_text(HEADER + "3.1\t0:00:03\tNA\tNA\tNA\tNA\tNA\tNA\tNA\tNA\n")
    (logs / "segment.log").write_text("2026-01-01 10:00:00,000 INFO x: case p1: stage segment started\n"
                                      "2026-01-01 10:00:10,000 INFO x: case p1: stage segment done in 10 s\n")
    from mandible_scaffold.report.provenance import benchmark_files, write_provenance

    prov = write_provenance(case_dir / "provenance.json", {"case": {"id": "p1"}}, [case_dir / "ct.nrrd"],
                            benchmark_files(logs))
    index = report.write_case_report("p1", artefacts, case_dir / "report", provenance=prov)
    return root, case_dir, index


def test_case_report_figures_and_page(full_case):
    root, case_dir, index = full_case
    out = case_dir / "report"
    assert index == out / "index.html" and index.is_file()
    expected = {name: report.figure_path(out, name) for name in report.FIGURES}
    for name, path in expected.items():
        assert path.is_file(), f"figure {name} missing ({path})"
        _not_blank(path)
    assert sorted(p.relative_to(out / "figures").as_posix() for p in (out / "figures").rglob("*.png")) == sorted(
        p.relative_to(out / "figures").as_posix() for p in expected.values())
    page = index.read_text()
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert len(srcs) == len(report.FIGURES)
    for src in srcs:  # relative links that resolve from the page's folder
        assert not src.startswith(("/", "http")) and (out / src).is_file(), src
    for text in ("Mesh quality", "scaffold.stl", "Symmetry plane", "0.310", "Provenance", "config SHA-256",
                 "62.82 %", "stage segment", "812 MB"):
        assert text in page, text
    assert "Not everything could be shown" not in page
    assert sorted(p.name for p in (out / "tables").glob("*.html")) == [
        "porosity.html", "provenance.html", "qa.html", "segmentation.html", "symmetry.html"]
    assert not list(case_dir.glob(".report*")), "temporary build folder left behind"


def test_case_report_only_what_exists(tmp_path):
    """A mask-input case stopped after reconstruction: no CT slice, no later stages, no porosity;
    a corrupt plane.json is reported, not fatal; null porosities are skipped."""
    case_dir = tmp_path / "results" / "m1"
    artefacts = make_case(case_dir, with_ct=False, stages=("original",))
    (case_dir / "plane.json").write_text("{not json")
    artefacts = report.existing_artefacts(case_dir)
    index = report.write_case_report("m1", artefacts, case_dir / "report")
    pngs = sorted(p.name for p in (case_dir / "report" / "figures").rglob("*.png"))
    assert pngs == ["original.png"]
    page = index.read_text()
    assert "plane.json: not readable as JSON" in page
    assert "Not in this case: mirror, repair, prosthesis, scaffold" in page
    # rerun in place replaces the old report
    report.write_case_report("m1", {"original": case_dir / "original.stl"}, case_dir / "report")
    assert sorted(p.name for p in (case_dir / "report" / "figures").rglob("*.png")) == ["original.png"]


def test_porosities_read_defensively():
    assert report.porosities(None) == {}
    flat = {"porosity.theoretical_paper": 0.7, "porosity.practical": None, "porosity.physical": {"physical": 0.62}}
    assert report.porosities(flat) == {"theoretical (paper)": pytest.approx(70.0),
                                       "physical (weighed)": pytest.approx(62.0)}
    top = {"theoretical_exact": 0.6282, "practical": float("nan")}  # porosity.analyse() output, top level
    assert report.porosities(top) == {"theoretical (exact)": pytest.approx(62.82)}
    assert report.plane_info({"normal": [1, 0], "rms_mm": "x", "confidence": None}) == {
        "point": None, "normal": None, "rms_mm": None, "confidence": None}


def test_log_errors_and_snakemake_failures(tmp_path):
    lg = tmp_path / "repair.log"
    lg.write_text("2026-01-01 10:00:00,000 INFO mandible_scaffold.repair.model: case p2: stage repair started\n"
                  "2026-01-01 10:00:01,000 ERROR mandible_scaffold.repair.model: unexpected failure:\n"
                  "Traceback (most recent call last):\n  File \"x.py\", line 1, in <module>\n"
                  "ValueError: bad mesh\n")
    msg = report.log_errors(lg)
    assert msg.startswith("ERROR mandible_scaffold.repair.model: unexpected failure") and msg.endswith("ValueError: bad mesh")
    sm_log = tmp_path / "run.snakemake.log"
    sm_log.write_text("Error in rule lattice:\n    message: None\n    jobid: 7\n"
                      "    output: results/p3/scaffold.stl\n"
                      "    log: logs/p3/lattice.log (check log file(s) for error details)\n\n"
                      "Error in rule repair:\n    jobid: 3\n    wildcards: case=p2\n")
    assert report.snakemake_failures([sm_log]) == {"p3": ["lattice"], "p2": ["repair"]}


def test_study_summary_with_failed_case(full_case, tmp_path):
    root, _, _ = full_case
    results, logs = root / "results", root / "logs"
    # p2: failed in repair (message in its log); p3: killed without a message (only Snakemake knows);
    # p4: never got going (no results at all)
    make_case(results / "p2", with_ct=False, stages=("original",))
    (logs / "p2").mkdir(parents=True, exist_ok=True)
    (logs / "p2" / "repair.log").write_text(
        "2026-01-01 10:00:00,000 INFO mandible_scaffold.repair.model: case p2: stage repair started\n"
        "2026-01-01 10:00:01,000 ERROR mandible_scaffold.repair.model: symmetry plane: only 12 % of the healthy "
        "surface lies within 1.0 mm of its mirror image\n")
    (logs / "p2" / "segment.benchmark.tsv").write_text(HEADER + "5\t0:00:05\t300\t600\t1\t1\t0\t0\t90\t4\n")
    make_case(results / "p3", with_ct=False, stages=("original",))
    sm_log = tmp_path / "x.snakemake.log"
    sm_log.write_text("Error in rule lattice:\n    jobid: 9\n    log: logs/p3/lattice.log (check log file(s) "
                      "for error details)\n")
    out = tmp_path / "study"
    rows = report.study_summary([results / c for c in ("p1", "p2", "p3", "p4")], out / "summary.csv", out,
                                logs_root=logs, expected=("original.stl", "report/index.html"),
                                snakemake_log=sm_log, out_html=out / "index.html")
    with open(out / "summary.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [r["case"] for r in table] == ["p1", "p2", "p3", "p4"]
    by = {r["case"]: r for r in table}
    assert by["p1"]["status"] == "ok" and by["p1"]["error"] == ""
    assert float(by["p1"]["porosity_theoretical_exact"]) == pytest.approx(62.82)
    assert 30 < float(by["p1"]["porosity_practical"]) < 80
    assert float(by["p1"]["volume_scaffold_mm3"]) < float(by["p1"]["volume_prosthesis_mm3"])
    assert float(by["p1"]["repair_hausdorff_mm"]) == pytest.approx(2.5)
    assert float(by["p1"]["symmetry_rms_mm"]) == pytest.approx(0.31)
    assert float(by["p1"]["time_segment_s"]) == pytest.approx(12.5) and by["p1"]["max_rss_reconstruct_mb"] == ""
    assert by["p2"]["status"] == "failed" and by["p2"]["failed_stage"] == "repair"
    assert "only 12 % of the healthy surface" in by["p2"]["error"]
    assert by["p2"]["porosity_practical"] == "" and float(by["p2"]["max_rss_mb"]) == pytest.approx(300)
    assert by["p3"]["status"] == "failed" and by["p3"]["failed_stage"] == "lattice"
    assert by["p4"]["status"] == "incomplete" and "original.stl" in by["p4"]["error"]
    assert len(rows) == 4
    for name in ("porosity", "volumes", "times", "memory"):
        _not_blank(out / f"{name}.png")
    page = (out / "index.html").read_text()
    assert "1 ok, 1 incomplete, 2 failed" in page and "only 12 % of the healthy surface" in page
    assert 'href="../results/p1/report/index.html"' in page or "p1/report/index.html" in page


def test_write_study_summary_never_raises(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert report.write_study_summary(["_study"]) is None  # a case named like the summary folder
    html_path = report.write_study_summary(["a", "b"])
    assert html_path == Path("results/_study/index.html") and html_path.is_file()
    with open("results/_study/summary.csv") as fh:
        assert [r["status"] for r in csv.DictReader(fh)] == ["incomplete", "incomplete"]
    assert Path("results/_study/report_targets.txt").read_text() == ""


def test_fine_lattice_figure_shows_a_full_resolution_detail(tmp_path, monkeypatch):
    """Above the display budget the scaffold figure is a decimated outline beside a detail at full
    resolution: decimation cannot resolve a fine lattice's channels (it draws false ones)."""
    from mandible_scaffold.report import render

    box = trimesh.creation.box(extents=(9, 9, 12))
    scaffold = _scaffold(box, r=0.5, t=1.5)
    monkeypatch.setattr(render, "MAX_DISPLAY_FACES", len(scaffold.faces) // 4)
    detail, half = report.scaffold_detail(scaffold)
    assert 1.0 <= half < 4.5 and 0 < len(detail.faces) < len(scaffold.faces)
    # full resolution: the detail's triangles are the scaffold's own, none merged
    key = lambda m: {tuple(np.round(np.sort(m.vertices[f], axis=0).ravel(), 6)) for f in m.faces}
    assert key(detail) <= key(scaffold)
    write_mesh(scaffold, tmp_path / "scaffold.stl")
    made = report.case_figures({"scaffold": tmp_path / "scaffold.stl"}, tmp_path / "out", problems := [])
    assert not problems and set(made) == {"scaffold", "section"}
    _not_blank(made["scaffold"])


def test_symmetry_table_shows_the_plane_uncertainty(tmp_path):
    write_json({"point": [0.1, 0, 0], "normal": [1, 0, 0], "rms_mm": 0.4,
                "uncertainty": {"plane_spread_mm": 1.234, "stump_misfit_mm": 0.5, "predicted_error_mm": 1.1,
                                "note": "text is not a figure"}}, tmp_path / "plane.json")
    rows = dict(map(tuple, report.case_tables({"plane": tmp_path / "plane.json"})["symmetry"]["rows"]))
    assert rows["plane spread at the rebuilt bone (mm, jackknife)"] == "1.23"
    assert rows["predicted repair error (mm; ranks cases, not calibrated)"] == "1.10"


def test_symmetry_table_names_what_bridged_the_midline_gap(tmp_path):
    """plane.json -> hole_fill (#27): the fill and its shapes, or why it fell back to the loft."""
    base = {"point": [0, 0, 0], "normal": [1, 0, 0], "rms_mm": 0.4}
    cases = [({"method": "shape_model", "shape_model_fit": "atlas", "atlas_shapes": 28, "atlas_skipped": 1},
              "shape_model (atlas: 28 shapes, 1 skipped)"),
             ({"method": "loft", "shape_model_fit": "atlas", "fell_back_to_loft": "only 3 of 28 atlas shapes"},
              "loft (shape_model could not be built: only 3 of 28 atlas shapes)"),
             ({"method": "loft"}, "loft")]
    for hf, shown in cases:
        write_json({**base, "hole_fill": hf}, tmp_path / "plane.json")
        rows = dict(map(tuple, report.case_tables({"plane": tmp_path / "plane.json"})["symmetry"]["rows"]))
        assert rows["gap across the midline bridged by"] == shown
    write_json(base, tmp_path / "plane.json")
    rows = dict(map(tuple, report.case_tables({"plane": tmp_path / "plane.json"})["symmetry"]["rows"]))
    assert "gap across the midline bridged by" not in rows
