"""The persistent TPMS unit-cell cache (scaffold/cell_cache.py): hit, miss on any key change,
corrupt or tampered entries recomputed (never trusted), atomic writes."""

import json

import numpy as np
import pytest

from mandible_scaffold.scaffold import cell_cache as C
from mandible_scaffold.scaffold import lattice as L

#: A cheap cell: isovalue given (no solve), coarse tolerance.
ARGS = ("gyroid", "skeletal", 3.0, None, 0.1, 0.04, True)


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(C.ENV, str(tmp_path / "cells"))
    return tmp_path / "cells"


def _same(a, b):
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("verts", "faces", "wall_of_face", "canon", "shift")) \
        and a.volume == b.volume and a.isovalue == b.isovalue and a.decimation == b.decimation


def test_miss_then_hit_gives_the_same_cell(cache):
    cell, solve = C.cached_cell_for(*ARGS)
    assert solve["cache"]["status"] == "miss"
    entries = list(cache.glob("*.npz"))
    assert [p.name for p in entries] == [solve["cache"]["key"] + ".npz"]
    assert not list(cache.glob("*.tmp"))
    again, solve2 = C.cached_cell_for(*ARGS)
    assert solve2["cache"]["status"] == "hit"
    assert _same(cell, again)
    assert {k: v for k, v in solve.items() if k != "cache"} == {k: v for k, v in solve2.items() if k != "cache"}


def test_any_key_change_is_a_miss(cache, monkeypatch):
    base = C.cell_key(*ARGS)
    changed = [("schwarz_p",) + ARGS[1:], ARGS[:1] + ("sheet",) + ARGS[2:], ARGS[:2] + (3.0 + 1e-12,) + ARGS[3:],
               ARGS[:3] + (0.6, None) + ARGS[5:], ARGS[:4] + (0.1 + 1e-12,) + ARGS[5:],
               ARGS[:5] + (0.039,) + ARGS[6:], ARGS[:6] + (False,)]
    keys = {C.cell_key(*a) for a in changed}
    assert len(keys) == len(changed) and base not in keys
    monkeypatch.setattr(C, "_code_version", lambda: "another tpms.py")
    assert C.cell_key(*ARGS) != base
    # the stored entry of the old key is not read for the new one
    monkeypatch.undo()
    monkeypatch.setenv(C.ENV, str(cache))
    C.cached_cell_for(*ARGS)
    monkeypatch.setattr(C, "_code_version", lambda: "another tpms.py")
    assert C.cached_cell_for(*ARGS)[1]["cache"]["status"] == "miss"


def test_code_version_follows_tpms_source_and_constants(monkeypatch):
    v = C._code_version()
    monkeypatch.setattr(C.tol, "TPMS_POROSITY_SOLVE_TOL", C.tol.TPMS_POROSITY_SOLVE_TOL / 2)
    assert C._code_version() != v


@pytest.mark.parametrize("damage", ["garbage", "truncated", "vertex moved", "vertex moved, digest redone",
                                    "wrong key"])
def test_a_corrupt_or_tampered_entry_is_recomputed_never_trusted(cache, damage):
    cell, solve = C.cached_cell_for(*ARGS)
    path = cache / (solve["cache"]["key"] + ".npz")
    raw = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"not a cell")
    elif damage == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    else:
        with np.load(path) as z:
            d = {k: np.array(z[k]) for k in z.files}
        meta = json.loads(str(d["meta"]))
        if damage.startswith("vertex moved"):
            # a vertex on a + wall moved by a hair: its twin on the - wall no longer matches
            v = int(np.nonzero(d["shift"].any(axis=1))[0][0])
            d["verts"][v] += 1e-6
            if damage.endswith("digest redone"):
                meta["sha256"] = C._digest(d)
        else:
            meta["key"] = "0" * 64
        d["meta"] = np.array(json.dumps(meta))
        np.savez(path, **d)
    again, solve2 = C.cached_cell_for(*ARGS)
    assert solve2["cache"]["status"] == "recomputed" and solve2["cache"]["reason"]
    assert _same(cell, again)
    assert C.cached_cell_for(*ARGS)[1]["cache"]["status"] == "hit"     # rewritten whole
    (w,) = L._cell_cache_warnings(solve2["cache"])
    assert w["code"] == "tpms_cell_cache_unreadable" and str(path) in w["message"]
    assert L._cell_cache_warnings(solve["cache"]) == []


def test_writes_are_atomic(cache, monkeypatch):
    C.cached_cell_for(*ARGS)
    path = next(cache.glob("*.npz"))
    before = path.read_bytes()
    real = np.savez

    def dies_half_way(fh, **arrays):
        real(fh, **{k: v for k, v in list(arrays.items())[:2]})
        raise OSError("disk full")
    monkeypatch.setattr(C.np, "savez", dies_half_way)
    rec = C._store(path, path.stem, *C.cached_cell_for(*ARGS))
    assert rec and "disk full" in rec
    assert path.read_bytes() == before                   # the old entry, whole
    assert not list(cache.glob("*.tmp")) and not list(cache.glob(".*"))
    monkeypatch.undo()
    monkeypatch.setenv(C.ENV, str(cache))
    assert C.cached_cell_for(*ARGS)[1]["cache"]["status"] == "hit"


def test_off_and_unwritable(tmp_path, monkeypatch):
    monkeypatch.setenv(C.ENV, "off")
    assert C.cache_dir() is None
    assert C.cached_cell_for(*ARGS)[1]["cache"]["status"] == "off"
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(C.ENV, str(blocker / "cells"))        # under a file: cannot be created
    cell, solve = C.cached_cell_for(*ARGS)
    assert solve["cache"]["status"] == "miss" and solve["cache"]["write_failed"]
    monkeypatch.delenv(C.ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert C.cache_dir() == tmp_path / "xdg" / "mandible-scaffold" / "tpms-cells"
