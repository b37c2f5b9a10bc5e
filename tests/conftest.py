"""Shared fixtures. Real third-party data lives in ../shared/data (see its README);
tests that need it are skipped cleanly when it is absent."""

from __future__ import annotations

import functools
import importlib.util
import re
import tarfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


@functools.lru_cache(maxsize=None)
def benchmark_module(name: str):
    """The script ``benchmarks/<name>.py`` loaded as a module (once per session): the tests check the
    benchmarks' own placement and measures, not copies of them."""
    spec = importlib.util.spec_from_file_location(f"{name}_for_tests", ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data, or skip the test when it is not there."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} (needs ../shared/data beside the project)")
    return path


@pytest.fixture(scope="session")
def cthead_dir(tmp_path_factory) -> Path:
    """The UNC/Stanford CThead slices unpacked into a temporary folder (113 raw files).

    Source: University of North Carolina (SoftLab, "Chapel Hill Volume Rendering Test Data Set,
    Vol. II"), North Carolina Memorial Hospital, and the Stanford volume data archive.
    """
    archive = shared_path("cthead", "cthead_stanford_unc_113slices.tar.gz")
    out = tmp_path_factory.mktemp("cthead")
    with tarfile.open(archive) as tar:
        tar.extractall(out, filter="data")
    return out / "cthead"


@pytest.fixture(scope="session")
def cthead_array(cthead_dir) -> np.ndarray:
    """Raw CThead values as an array of shape (256 columns, 256 rows, 113 slices), slice 1 first
    (top of the head). Values are uncalibrated: HU is about value - 1024. Voxel size is not
    documented; we assume 1 x 1 x 2 mm."""
    files = sorted(cthead_dir.glob("CThead.*"), key=lambda p: int(re.search(r"(\d+)$", p.name).group(1)))
    assert len(files) == 113
    slices = [np.fromfile(f, dtype=">i2").reshape(256, 256).T for f in files]
    return np.stack(slices, axis=2).astype(np.int16)


@pytest.fixture(scope="session", autouse=True)
def _tpms_cell_cache(tmp_path_factory):
    """The persistent TPMS cell cache in a session folder, never the user's (tests stay hermetic)."""
    import os

    old = os.environ.get("MANDIBLE_SCAFFOLD_CELL_CACHE")
    os.environ["MANDIBLE_SCAFFOLD_CELL_CACHE"] = str(tmp_path_factory.mktemp("tpms_cells"))
    yield
    if old is None:
        os.environ.pop("MANDIBLE_SCAFFOLD_CELL_CACHE", None)
    else:
        os.environ["MANDIBLE_SCAFFOLD_CELL_CACHE"] = old
