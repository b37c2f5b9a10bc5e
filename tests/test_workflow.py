"""End-to-end Snakemake runs on a small phantom: outputs, caching, change tracking, errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mandible_scaffold import workflow

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.workflow

#: Small enough for CI (a few seconds a stage), large enough to hold a real mandible.
SMALL_PHANTOM = {"shape": [160, 160, 70], "pixel_spacing_mm": 1.25, "slice_spacing_mm": 1.6, "seed": 3}


def small_case(case_id="tiny", **over):
    case = {"case": {"id": case_id}, "input": {"kind": "phantom", "phantom": dict(SMALL_PHANTOM)}}
    for key, val in over.items():
        case[key] = val
    return case


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A copy of the workflow files (not results) in a temporary folder."""
    dst = tmp_path_factory.mktemp("project")
    for name in ("Snakefile", "rules", "scripts", "config"):
        src = ROOT / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, dst / name)
    return dst


def snakemake(project, configfile, *args, check=True):
    cmd = [sys.executable, "-m", "snakemake", "--cores", "2", "--configfile", str(configfile), *args]
    proc = subprocess.run(cmd, cwd=project, capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"snakemake failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def planned_jobs(project, configfile):
    """Rule names Snakemake would run now (dry run)."""
    proc = snakemake(project, configfile, "-n", "--quiet", "rules")
    text = proc.stdout + proc.stderr
    if "Nothing to be done" in text:
        return {}
    jobs = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit() and parts[0] not in ("job", "total"):
            jobs[parts[0]] = int(parts[1])
    return jobs


def write_yaml(path, data):
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_run_then_cache_then_rerun_only_what_changed(project):
    cfg = write_yaml(project / "tiny.yaml", small_case())
    snakemake(project, cfg)
    out = project / "results" / "tiny"
    qa = json.loads((out / "original.qa.json").read_text())
    assert qa["watertight"] and qa["shells"] == 1 and qa["volume_mm3"] > 30_000
    for log in ("phantom", "import_ct", "segment", "reconstruct"):
        assert (project / "logs" / "tiny" / f"{log}.log").is_file()
        assert (project / "logs" / "tiny" / f"{log}.benchmark.tsv").is_file()

    assert planned_jobs(project, cfg) == {}, "an unchanged rerun must do nothing"

    write_yaml(cfg, small_case(segmentation={"surface": {"smoothing_iterations": 4}}))
    assert set(planned_jobs(project, cfg)) == {"reconstruct", "all"}

    write_yaml(cfg, small_case(segmentation={"hu_min": 600}))
    assert set(planned_jobs(project, cfg)) == {"segment", "reconstruct", "all"}

    changed = dict(SMALL_PHANTOM, seed=4)
    write_yaml(cfg, {"case": {"id": "tiny"}, "input": {"kind": "phantom", "phantom": changed}})
    assert set(planned_jobs(project, cfg)) == {"phantom", "import_ct", "segment", "reconstruct", "all"}


def test_code_change_invalidates_its_stage(monkeypatch, tmp_path):
    fake = tmp_path / "surface.py"
    fake.write_text("x = 1\n")
    real = workflow.module_file
    monkeypatch.setattr(workflow, "module_file", lambda name: fake if name == "surface" else real(name))
    before = {stage: workflow.code_hash(stage) for stage in workflow.STAGE_MODULES}
    fake.write_text("x = 2\n")
    after = {stage: workflow.code_hash(stage) for stage in workflow.STAGE_MODULES}
    assert before["reconstruct"] != after["reconstruct"]
    assert before["segment"] == after["segment"] and before["phantom"] == after["phantom"]


def test_bad_case_fails_dry_run_with_clear_message(project):
    cfg = write_yaml(project / "bad.yaml", small_case(case_id="../evil"))
    proc = snakemake(project, cfg, "-n", check=False)
    assert proc.returncode != 0
    assert "case.id" in proc.stderr + proc.stdout and "../evil" in proc.stderr + proc.stdout


def test_missing_input_path_is_named(project):
    cfg = write_yaml(project / "nodicom.yaml",
                     {"case": {"id": "nodicom"}, "input": {"kind": "dicom", "path": "no/such/folder"}})
    proc = snakemake(project, cfg, "-n", check=False)
    assert proc.returncode != 0
    assert "no/such/folder" in proc.stderr + proc.stdout


def test_failing_stage_leaves_no_output(project):
    # A window above every phantom value: segmentation must fail and write nothing.
    cfg = write_yaml(project / "empty.yaml",
                     small_case(case_id="emptywin", segmentation={"hu_min": 20000, "hu_max": 30000}))
    proc = snakemake(project, cfg, check=False)
    assert proc.returncode != 0
    out = project / "results" / "emptywin"
    assert (out / "ct.nrrd").is_file(), "the CT import that succeeded is kept"
    assert not (out / "mandible_mask.nrrd").exists() and not (out / "original.stl").exists()
    log = (project / "logs" / "emptywin" / "segment.log").read_text()
    assert "HU" in log and "20000" in log
