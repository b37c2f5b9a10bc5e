"""Surface-mesh input (input.kind: mesh): open cuts capped, fragments dropped, bad holes named."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mandible_scaffold.config import DefectSettings, MeshInput, load_case, parse_case
from mandible_scaffold.defect import defect_region, to_manifold, to_trimesh
from mandible_scaffold.errors import ConfigError, InputError
from mandible_scaffold.meshinput import boundary_loops, import_mesh, open_mesh_from_closed, open_sample_from_mask
from mandible_scaffold.repair import synthetic_mandible

from conftest import shared_path

ROOT = Path(__file__).resolve().parents[1]

LATERAL = DefectSettings(planes=[{"point": [14.3, -42.1, 0], "normal": [0.85, 0.52, 0]},
                                 {"point": [38.0, -14.0, 0], "normal": [-0.4, -0.9, 0]}])


@pytest.fixture(scope="module")
def stumps():
    """(closed two-stump mandible after a lateral resection, the same open at both cuts)."""
    m = synthetic_mandible()
    region = defect_region(m, LATERAL)
    closed = to_trimesh(to_manifold(m, "m") - region.manifold)
    return closed, open_mesh_from_closed(closed, region.planes())


def _settings(path, **kw):
    return MeshInput(kind="mesh", path=path, **kw)


def test_open_cuts_capped_fragment_dropped(stumps, tmp_path):
    closed, opened = stumps
    assert len(boundary_loops(opened)) == 2 and not opened.is_watertight
    chip = trimesh.creation.icosphere(radius=2.5).apply_translation([0, -30, -30])
    path = tmp_path / "open.stl"
    trimesh.util.concatenate([opened, chip]).export(path)
    mesh, report = import_mesh(path, _settings(path), max_pieces=2)
    assert mesh.is_volume and report["pieces"] == 2
    # capping with the loops' own vertices restores the closed stumps exactly
    assert mesh.volume == pytest.approx(closed.volume, rel=1e-5)
    assert [c["kind"] for c in report["caps"]] == ["planar cut", "planar cut"]
    assert len(report["dropped"]) == 1 and report["dropped"][0]["hull_volume_mm3"] < 70
    assert report["warnings"][0]["code"] == "mesh_fragments_dropped"
    # one piece allowed (no defect): the two stumps are refused with the count and what to do
    with pytest.raises(InputError, match="2 separate pieces remain"):
        import_mesh(path, _settings(path), max_pieces=1)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_formats_and_units(stumps, tmp_path, suffix):
    closed, opened = stumps
    path = tmp_path / f"open{suffix}"
    metres = opened.copy().apply_scale(1e-3)
    metres.export(path)
    with pytest.raises(InputError, match="unit_mm"):
        import_mesh(path, _settings(path), max_pieces=2)   # in metres every piece looks like a fragment
    mesh, report = import_mesh(path, _settings(path, unit_mm=1000.0), max_pieces=2)
    assert mesh.is_volume and mesh.volume == pytest.approx(closed.volume, rel=1e-4)


def test_ras_frame_is_flipped(stumps, tmp_path):
    closed, opened = stumps
    path = tmp_path / "ras.stl"
    opened.copy().apply_transform(np.diag([-1.0, -1.0, 1.0, 1.0])).export(path)
    mesh, _ = import_mesh(path, _settings(path, frame="RAS"), max_pieces=2)
    np.testing.assert_allclose(mesh.bounds, closed.bounds, atol=1e-4)
    assert mesh.volume > 0


def test_hole_that_is_not_a_cut_is_named(stumps, tmp_path):
    closed, opened = stumps
    # a 5 mm patch torn out of the curved front of the chin
    centre = closed.vertices[np.argmin(closed.vertices[:, 1])]
    torn = opened.copy()
    torn.update_faces(np.linalg.norm(opened.triangles_center - centre, axis=1) > 5.0)
    torn.remove_unreferenced_vertices()
    path = tmp_path / "torn.stl"
    torn.export(path)
    with pytest.raises(InputError) as err:
        import_mesh(path, _settings(path), max_pieces=2)
    msg = str(err.value)
    assert "1 hole(s) in the mesh are not resection cuts" in msg and "out of plane" in msg
    assert str(path) in msg and "input.kind: mask" in msg


def test_small_glitch_hole_is_closed(stumps, tmp_path):
    closed, _ = stumps
    glitch = closed.copy()
    k = int(np.argmax(glitch.triangles_center[:, 2]))   # one face off the top of a condyle
    keep = np.ones(len(glitch.faces), bool)
    keep[k] = False
    glitch.update_faces(keep)
    path = tmp_path / "glitch.ply"
    glitch.export(path)
    mesh, report = import_mesh(path, _settings(path), max_pieces=2)
    assert mesh.is_volume and [c["kind"] for c in report["caps"]] == ["planar cut"]   # three corners are always coplanar


def test_mesh_case_config():
    case = {"case": {"id": "m"}, "input": {"kind": "mesh", "path": "x.stl"}}
    assert parse_case(case).input.unit_mm == 1.0
    with pytest.raises(ConfigError, match="input.kind = mesh has no CT"):
        parse_case({**case, "prosthesis": {"teeth": "hu"}})
    with pytest.raises(ConfigError, match="input.frame"):
        parse_case({**case, "input": {"kind": "mesh", "path": "x.stl", "frame": "RAI"}})
    sample = load_case(ROOT / "config" / "cases" / "mesh_0522c0014.yaml")
    assert sample.input.kind == "mesh" and sample.defect is not None


@pytest.mark.workflow
@pytest.mark.shared
def test_mesh_case_runs_to_scaffold(tmp_path):
    """config/cases/mesh_0522c0014.yaml: a real mask exported as an open decimated STL, to the scaffold."""
    mask = shared_path("mandible_masks", "validation_oncologist_0522c0014.nrrd")
    proj = tmp_path / "proj"
    proj.mkdir()
    for name in ("Snakefile", "rules", "scripts", "config"):
        src = ROOT / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, proj / name)
    case = load_case(ROOT / "config" / "cases" / "mesh_0522c0014.yaml")
    sample = open_sample_from_mask(mask, case.defect, target_faces=12000)
    assert len(boundary_loops(sample)) == 2 and not sample.is_watertight
    (proj / case.input.path).parent.mkdir(parents=True)
    sample.export(proj / case.input.path)
    cmd = [sys.executable, "-m", "snakemake", "--cores", "2", "--configfile", "config/cases/mesh_0522c0014.yaml"]
    proc = subprocess.run(cmd, cwd=proj, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proj / "results" / case.case.id
    qa = json.loads((out / "original.qa.json").read_text())
    assert qa["shells"] == 2 and len(qa["mesh_import"]["caps"]) == 2 and len(qa["mesh_import"]["dropped"]) == 1
    assert not (out / "mandible_mask.nrrd").exists() and not (out / "ct.nrrd").exists()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["repair"]["method"] == "mirror" and metrics["repair"]["position"] == 1
    assert 0.5 < metrics["porosity"]["practical"]["value"] < 0.75
    assert (out / "scaffold.3mf").is_file() and (out / "report" / "index.html").is_file()
