"""Regression of the sample cases against tests/expected/*.json, and run-to-run reproducibility.

The CI variants of both sample cases (mandible_scaffold.workflow.regression.CI_GRID) run through real
snakemake in a temporary project copy; phantom_left runs a second time in another fresh folder,
concurrently, for the reproducibility check. After a deliberate change of results:

    python -m mandible_scaffold.workflow.regression update --all
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mandible_scaffold.workflow import regression as reg

ROOT = Path(__file__).resolve().parents[1]
EXPECTED = ROOT / "tests" / "expected"
REPRO_CASE = "phantom_left"

#: Sample cases known not to run through yet, with why (strict: an unexpected pass fails, so the
#: marker goes when the case is fixed and its expected file made with the update command).
KNOWN_BROKEN: dict[str, str] = {}


def sample_cases():
    return [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_BROKEN[n])) if n in KNOWN_BROKEN
            else n for n in reg.SAMPLE_CASES]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run 1: both sample cases' CI variants (2 cores); run 2: phantom_left again in another
    fresh folder (1 core), at the same time. Returns their case folders."""
    cases = {name: reg.ci_case(name, ROOT) for name in reg.SAMPLE_CASES}
    p1 = reg.prepare_project(tmp_path_factory.mktemp("regression_run1") / "project", ROOT)
    p2 = reg.prepare_project(tmp_path_factory.mktemp("regression_run2") / "project", ROOT)
    first = reg.start_run(p1, list(cases.values()), cores=2)
    second = reg.start_run(p2, [cases[REPRO_CASE]], cores=1)
    try:
        reg.wait_run(first, p1, check=False)
        reg.wait_run(second, p2, check=False)
    finally:
        reg.stop_run(first)
        reg.stop_run(second)
    return {"first": {n: p1 / "results" / c["case"]["id"] for n, c in cases.items()},
            "second": p2 / "results" / cases[REPRO_CASE]["case"]["id"]}


def finished(case_dir):
    """The case folder, or fail with the errors of its run (a failed case has no metrics)."""
    if not reg.case_finished(case_dir):
        pytest.fail(f"{case_dir.name}: the run failed:\n{reg.run_errors(case_dir.parents[1], case_dir.name)}",
                    pytrace=False)
    return case_dir


# --------------------------------------------------------------------------- end to end


@pytest.mark.workflow
@pytest.mark.parametrize("name", sample_cases())
def test_sample_case_matches_expected(runs, name):
    case_dir = finished(runs["first"][name])
    expected_path = EXPECTED / f"{name}.json"
    assert expected_path.is_file(), f"{expected_path}: missing; make it with: {reg.update_command()}"
    expected = json.loads(expected_path.read_text())
    assert expected["case_config"] == reg.ci_case(name, ROOT), (
        f"config/cases/{name}.yaml (or regression.CI_GRID) changed since {expected_path} was made; "
        f"if deliberate: {reg.update_command()}")
    problems = reg.check_case(case_dir, expected_path)
    if problems:
        pytest.fail(reg.failure_message(case_dir, expected_path, problems), pytrace=False)


@pytest.mark.workflow
def test_same_case_twice_gives_identical_outputs(runs):
    a, b = finished(runs["first"][REPRO_CASE]), finished(runs["second"])
    hashes = reg.output_hashes(a)
    for name in ("original.stl", "repair.stl", "mirror.stl", "prosthesis.stl", "negative.stl", "scaffold.stl",
                 "scaffold.3mf", f"print/{a.name}_scaffold.stl", f"print/{a.name}_prosthesis.stl",
                 "ct.nrrd", "mandible_mask.nrrd", "phantom/truth/labels.nrrd"):
        assert name in hashes, name
    # NRRD headers compared without pynrrd's write-time comment (see the next test).
    problems = reg.reproducibility_diff(a, b, ignore_nrrd_date=True)
    assert not problems, "two runs of the same case differ:\n" + "\n".join(problems)
    assert reg.stable_json(a, "metrics.json") == reg.stable_json(b, "metrics.json")
    assert reg.key_figures(a) == reg.key_figures(b)


def _declared_mem_mb(case_config: dict, case_dir=None) -> dict[str, int]:
    """resources.mem_mb of every rule (what a cluster job is given, and killed above); the scaffold
    rule's as Snakemake evaluates it before the job runs, with the case's prosthesis built."""
    import re

    from mandible_scaffold.config import load_study
    from mandible_scaffold.workflow.snakemake_glue import Study

    out = {}
    for smk in sorted((ROOT / "rules").glob("*.smk")):
        for rule, body in re.findall(r"^rule (\w+):\n(.*?)(?=^rule |\Z)", smk.read_text(), re.M | re.S):
            m = re.search(r"mem_mb=(\d+)", body)
            if m:
                out[rule] = int(m.group(1))
    prosthesis = None if case_dir is None else case_dir / "prosthesis.stl"
    out["scaffold"] = Study(load_study(case_config)).scaffold_mem_mb(case_config["case"]["id"], prosthesis)
    return out


@pytest.mark.workflow
def test_every_stage_stays_within_its_declared_memory(runs):
    # a stage over its resources.mem_mb is killed on a cluster (the CI midline prosthesis once took
    # 5.4 GB of its 4000 MB). The peak is the larger of Snakemake's sampled max_rss (benchmark TSV)
    # and the stage's own ru_maxrss (its log), which a short peak cannot slip past.
    from mandible_scaffold.report.provenance import stage_benchmarks, stage_peak_mb

    over, unknown, unlogged, seen = [], [], [], 0
    for name, case_dir in runs["first"].items():
        declared = _declared_mem_mb(reg.ci_case(name, ROOT), case_dir)
        logs = case_dir.parents[1] / "logs" / case_dir.name
        for stage, bench in stage_benchmarks(sorted(logs.glob("*.benchmark.tsv")))["stages"].items():
            if stage not in declared:
                unknown.append(stage)
                continue
            if bench["mem_mb"] != declared[stage]:  # what the stage checks its own peak against
                unlogged.append(f"{case_dir.name}/{stage}: {bench['mem_mb']} != {declared[stage]}")
            peak = stage_peak_mb(bench)
            if peak is not None:
                seen += 1
                if peak > declared[stage]:
                    over.append(f"{case_dir.name}/{stage}: {peak:.0f} MB > mem_mb {declared[stage]}")
    assert not unknown, f"no literal resources.mem_mb found in rules/*.smk for {sorted(set(unknown))}"
    assert seen >= 3 * 8, f"only {seen} stage peaks found"
    assert not unlogged, "a stage log's mem_mb is not its rule's: " + "; ".join(unlogged)
    assert not over, "stages over their rule's resources.mem_mb: " + "; ".join(over)


@pytest.mark.workflow
def test_nrrd_outputs_carry_no_write_time(runs):
    case_dir = finished(runs["first"][REPRO_CASE])
    dated = [p.relative_to(case_dir).as_posix() for p in sorted(case_dir.rglob("*.nrrd")) if reg.nrrd_date_line(p)]
    assert not dated, f"NRRD headers with a write time: {dated}"


@pytest.mark.workflow
def test_cli_check_and_update(runs, tmp_path):
    case_dir = finished(runs["first"][REPRO_CASE])
    expected = tmp_path / "expected.json"
    cli = [sys.executable, "-m", "mandible_scaffold.workflow.regression"]
    args = ["--case-dir", str(case_dir), "--expected", str(expected)]
    proc = subprocess.run(cli + ["update", *args], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert subprocess.run(cli + ["check", *args], capture_output=True, text=True).returncode == 0
    record = json.loads(expected.read_text())
    record["values"]["volume_mm3.scaffold"] *= 1.05
    record["values"]["repair.method"] = "fill"
    expected.write_text(json.dumps(record))
    proc = subprocess.run(cli + ["check", *args], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "volume_mm3.scaffold" in proc.stderr and "repair.method" in proc.stderr
    assert reg.update_command() in proc.stderr
    # the one-case update the failure message prints keeps the case_config already recorded
    record["case_config"] = {"case": {"id": REPRO_CASE}}
    expected.write_text(json.dumps(record))
    assert subprocess.run(cli + ["update", *args], capture_output=True, text=True).returncode == 0
    assert json.loads(expected.read_text())["case_config"] == {"case": {"id": REPRO_CASE}}


# --------------------------------------------------------------------------- the comparison itself


def _figures():
    return json.loads((EXPECTED / "phantom_left.json").read_text())["values"]


def test_compare_respects_tolerances():
    exp = _figures()
    assert reg.compare(copy.deepcopy(exp), exp) == []

    def problems(key, value):
        act = copy.deepcopy(exp)
        act[key] = value
        return reg.compare(act, exp)

    assert problems("volume_mm3.repair", exp["volume_mm3.repair"] * 1.003) == []
    assert problems("volume_mm3.repair", exp["volume_mm3.repair"] * 1.02)
    assert problems("volume_mm3.scaffold", exp["volume_mm3.scaffold"] * 0.995) == []
    assert problems("volume_mm3.scaffold", exp["volume_mm3.scaffold"] * 0.97)
    assert problems("porosity.practical", exp["porosity.practical"] + 0.003) == []
    assert problems("porosity.practical", exp["porosity.practical"] + 0.01)
    assert problems("porosity.theoretical_exact", exp["porosity.theoretical_exact"] + 1e-6)
    n = np.array(exp["plane.normal"])
    tilt = lambda deg: (np.cos(np.radians(deg)) * n + np.sin(np.radians(deg)) * np.cross(n, [0, 0, 1.0])
                        / np.linalg.norm(np.cross(n, [0, 0, 1.0]))).tolist()
    assert problems("plane.normal", tilt(0.1)) == []
    assert problems("plane.normal", tilt(1.0))
    assert problems("plane.normal", (-n).tolist()) == [], "a plane normal has no sign"
    assert problems("repair.method", "fill")
    assert problems("repair.position", 3)
    assert problems("qa.scaffold.watertight", False)
    act = copy.deepcopy(exp)
    del act["scaffold.triangles"]
    act["new.figure"] = 1.0
    msgs = reg.compare(act, exp)
    assert any("scaffold.triangles" in m and "missing" in m for m in msgs)
    assert any("new.figure" in m for m in msgs)


@pytest.mark.parametrize("name", sample_cases())
def test_expected_files_are_complete(name):
    """Made by the update command (tolerances and config recorded), and every float figure has a
    tolerance (an exact float comparison would break on any platform change)."""
    assert (EXPECTED / f"{name}.json").is_file(), f"make it with: {reg.update_command()}"
    record = json.loads((EXPECTED / f"{name}.json").read_text())
    assert record["case"] == name + reg.CI_SUFFIX
    assert record["tolerances"] == [[p, r] for p, r in reg.TOLERANCES]
    values = record["values"]
    assert values["repair.position"] == (1 if name.startswith("phantom_left") else 3)
    for key, value in values.items():
        floats = isinstance(value, float) or (isinstance(value, list) and any(isinstance(v, float) for v in value))
        if floats:
            assert "exact" not in reg.tolerance_for(key, record["tolerances"]), key


def test_reproducibility_diff_sees_differences(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d, seconds, volume in ((a, 1.5, 100.0), (b, 2.5, 100.0)):
        d.mkdir()
        (d / "segmentation.json").write_text(json.dumps({"volume_mm3": volume, "timing_s": {"x": seconds}}))
        (d / "metrics.json").write_text(json.dumps({"porosity": {"practical": {"value": 0.6}}}))
        (d / "part.stl").write_bytes(b"\0" * 84)
    # results hold no timings (stages move them to logs/): one left in a result is a difference
    assert reg.reproducibility_diff(a, b) == ["segmentation.json.timing_s.x: 1.5 != 2.5"]
    for d in (a, b):
        (d / "segmentation.json").write_text(json.dumps({"volume_mm3": 100.0}))
    assert reg.reproducibility_diff(a, b) == []
    (b / "metrics.json").write_text(json.dumps({"porosity": {"practical": {"value": 0.6000001}}}))
    (b / "part.stl").write_bytes(b"\0" * 83 + b"\1")
    problems = reg.reproducibility_diff(a, b)
    assert any(p.startswith("metrics.json.porosity.practical.value") for p in problems)
    assert any(p.startswith("part.stl") for p in problems)
    for name, keys in reg.VOLATILE_KEYS.items():
        for key, why in keys.items():
            assert len(why) > 20, (name, key)


def test_nrrd_date_is_the_only_thing_ignored(tmp_path):
    from mandible_scaffold.ct.volume import Volume, save_volume

    vol = Volume(np.arange(24, dtype=np.int16).reshape(2, 3, 4), np.eye(4))
    save_volume(tmp_path / "a.nrrd", vol)
    raw = (tmp_path / "a.nrrd").read_bytes()
    header, _, body = raw.partition(b"\n\n")
    # the same file written at another time (a no-op once save_volume writes no date)
    other = reg._PYNRRD_DATE.sub(b"# on 1999-01-01 00:00:00(GMT).\n", header + b"\n", count=1)[:-1]
    (tmp_path / "b.nrrd").write_bytes(other + b"\n\n" + body)
    assert reg.file_hash(tmp_path / "a.nrrd", True) == reg.file_hash(tmp_path / "b.nrrd", True)
    (tmp_path / "c.nrrd").write_bytes(other + b"\n\n" + body[:-1] + bytes([body[-1] ^ 1]))
    assert reg.file_hash(tmp_path / "a.nrrd", True) != reg.file_hash(tmp_path / "c.nrrd", True)


def truth_crowns(case_dir):
    """Points (LPS mm) of the phantom's lower-tooth crowns in the defect: lower-tooth voxels of the
    truth's defect mask outside the bone envelope; and the voxel volume (mm³)."""
    from mandible_scaffold.ct import phantom as P
    from mandible_scaffold.ct.volume import load_nrrd

    truth = json.loads((case_dir / "phantom" / "truth" / "truth.json").read_text())
    labels = load_nrrd(case_dir / "phantom" / "truth" / "labels.nrrd")
    defect = load_nrrd(case_dir / "phantom" / "truth" / "defect.nrrd")
    pts = labels.index_to_world(np.argwhere((labels.data == P.LOWER_TEETH) & (defect.data > 0)).astype(float))
    pose = np.asarray(truth["pose"]["head_to_scanner"], float)
    head = (np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(pose).T)[:, :3] / truth["pose"]["scale"]
    S, N = P.arch().lookup(head[:, 0].astype(np.float32), head[:, 1].astype(np.float32))
    sdf = P.mandible_sdf(head[:, 0].astype(np.float32), head[:, 1].astype(np.float32),
                         head[:, 2].astype(np.float32), S, N)
    return pts[sdf > 0], float(np.prod(labels.spacing))


@pytest.mark.workflow
@pytest.mark.parametrize("name", reg.SAMPLE_CASES)
def test_sample_prosthesis_keeps_no_crowns(runs, name):
    """Teeth are removed from the midline prosthesis as from the lateral one: at most 2 % of the
    truth crowns in the defect are left in it."""
    import trimesh

    case_dir = finished(runs["first"][name])
    crowns, vv = truth_crowns(case_dir)
    assert len(crowns) * vv > 300, "the defect held crowns"
    mesh = trimesh.load(case_dir / "prosthesis.stl", force="mesh")
    left = int(np.count_nonzero(mesh.contains(crowns)))
    assert left <= 0.02 * len(crowns), f"{name}: {left * vv:.0f} of {len(crowns) * vv:.0f} mm³ of crowns left"


@pytest.mark.workflow
def test_sample_prosthesis_covers_the_true_defect_bone(runs):
    """Issue 8: the segmentation must not lose bone that the repair would mirror into the
    prosthesis (the sample's chin border once went: the prosthesis held about 81 % of the true
    defect bone, 55 % of its lowest 10 mm). Truth: the phantom's mandible-bone voxels (label 1,
    intact labels) inside the removed defect region."""
    import trimesh

    from mandible_scaffold.ct import phantom as P
    from mandible_scaffold.ct.volume import load_nrrd

    case_dir = finished(runs["first"]["phantom_left"])
    labels = load_nrrd(case_dir / "phantom" / "truth" / "labels.nrrd")
    defect = load_nrrd(case_dir / "phantom" / "truth" / "defect.nrrd")
    pts = labels.index_to_world(np.argwhere((labels.data == P.MANDIBLE) & (defect.data > 0)).astype(float))
    assert len(pts) * float(np.prod(labels.spacing)) > 5000, "the defect held bone"
    rng = np.random.default_rng(0)
    pts = pts[rng.choice(len(pts), min(len(pts), 2000), replace=False)]
    mesh = trimesh.load(case_dir / "prosthesis.stl", force="mesh")
    # trimesh's ray containment holds candidate arrays per point: in batches (1000 points at once
    # took 3.8 GB, 250 at a time 1.2 GB)
    inside = np.concatenate([mesh.contains(pts[i:i + 250]) for i in range(0, len(pts), 250)])
    assert inside.mean() >= 0.97, f"prosthesis covers {inside.mean():.3f} of the true defect bone"
    low = pts[:, 2] <= pts[:, 2].min() + 10.0
    assert inside[low].mean() >= 0.9, f"lowest 10 mm covered {inside[low].mean():.3f}"
