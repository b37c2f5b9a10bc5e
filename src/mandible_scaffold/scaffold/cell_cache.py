"""Persistent, content-addressed cache of solved TPMS unit cells (issue #30).

A unit cell (:func:`mandible_scaffold.scaffold.tpms._cell_for`: the isovalue solved for the porosity,
the cell meshed, decimated and its vertices placed) depends only on its settings and on the code
that makes it, never on a patient: a study reuses one cell for every case. Solving it costs 0.5-5 s
per process (one to five decimations); reading it back costs milliseconds.

Key
    SHA-256 of the cell's settings (kind, form, period, porosity or isovalue, chord tolerance,
    decimate), the code version (SHA-256 of ``tpms.py``'s source and of this module's format number),
    every ``tolerances.TPMS_*`` constant, and the manifold3d and numpy versions (the level set is
    manifold3d's). Any change gives a new key; an old entry is never read for it.
Where
    ``$MANDIBLE_SCAFFOLD_CELL_CACHE`` if set (``off``, ``0`` or empty: no cache), else the user's
    cache directory, ``$XDG_CACHE_HOME/mandible-scaffold/tpms-cells`` (``~/.cache/...`` without
    ``XDG_CACHE_HOME``). The user cache, not ``results/``: a cell is shared by every case and every
    study on the machine that asks for the same settings, and deleting ``results/`` of one study
    should not make the next one pay again. The workflow does not set it; a user who wants the cache
    beside the results sets the variable (e.g. ``results/.cache/tpms-cells``).
Writes
    Atomic: the entry is written to a temporary file in the cache directory and renamed onto its
    name (``os.replace``), so a reader sees the whole old entry, the whole new one, or none. An
    unwritable directory only loses the cache (recorded, the cell is still returned).
Reads
    Never trusted: the entry's stored key must be its own, its arrays' SHA-256 must match, the mesh
    must be a valid closed Manifold (``status()``) of the stored volume, and its + walls must be the
    - walls shifted by a period bit for bit (what the tiling's welding relies on). An entry that
    fails any of these (or cannot be read) is recomputed and overwritten, and the cell's record says
    so (``cache.status`` ``"recomputed"`` with the reason; the scaffold report warns
    ``tpms_cell_cache_unreadable``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from mandible_scaffold import tolerances as tol
from mandible_scaffold.outputs import default_mode
from mandible_scaffold.scaffold import tpms

#: Bumped when the stored layout changes.
FORMAT = 1
ENV = "MANDIBLE_SCAFFOLD_CELL_CACHE"
_ARRAYS = ("verts", "faces", "wall_of_face", "canon", "shift")
_SCALARS = ("kind", "form", "period", "isovalue", "divisions", "volume", "chord_error_mm", "chord_tolerance_mm",
            "triangles_grid")


def cache_dir() -> Optional[Path]:
    """The cache directory (not created here), or None when the cache is off."""
    env = os.environ.get(ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "0", "off", "none", "false") else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mandible-scaffold" / "tpms-cells"


def _code_version() -> str:
    h = hashlib.sha256(Path(tpms.__file__).read_bytes())
    h.update(f"format {FORMAT}".encode())
    consts = {k: repr(getattr(tol, k)) for k in sorted(vars(tol)) if k.startswith("TPMS_")}
    h.update(json.dumps(consts, sort_keys=True).encode())
    import manifold3d

    h.update(f"manifold3d {manifold3d.version() if hasattr(manifold3d, 'version') else '?'} numpy {np.__version__}"
             .encode())
    return h.hexdigest()


def cell_key(kind: str, form: str, period: float, porosity, isovalue, chord_tolerance_mm: float,
             decimate: bool) -> str:
    """The entry's name: SHA-256 (hex) of the settings and the code version."""
    settings = {"kind": kind, "form": form, "period_mm": repr(float(period)),
                "porosity": None if porosity is None else repr(float(porosity)),
                "isovalue": None if isovalue is None else repr(float(isovalue)),
                "chord_tolerance_mm": repr(float(chord_tolerance_mm)), "decimate": bool(decimate),
                "code": _code_version()}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def _digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in _ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name} {a.dtype.str} {a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _store(path: Path, key: str, cell: "tpms.TpmsCell", solve: dict) -> Optional[str]:
    """Write the entry atomically; returns None, or why it could not be written."""
    arrays = {"verts": np.asarray(cell.verts, np.float64), "faces": np.asarray(cell.faces, np.int64),
              "wall_of_face": np.asarray(cell.wall_of_face, np.int64), "canon": np.asarray(cell.canon, np.int64),
              "shift": np.asarray(cell.shift, np.int64)}
    meta = {"format": FORMAT, "key": key, "sha256": _digest(arrays),
            "cell": {k: getattr(cell, k) for k in _SCALARS}, "decimation": cell.decimation,
            "solve": {k: v for k, v in solve.items() if k != "cache"}}
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:16]}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
        os.chmod(tmp, default_mode(False))       # mkstemp's 0600, not what the user's umask asks
        os.replace(tmp, path)
        return None
    except OSError as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        return f"{type(exc).__name__}: {exc}"


def _load(path: Path, key: str) -> tuple["tpms.TpmsCell", dict]:
    """The entry at ``path``, checked; raises ValueError (or OSError) saying what is wrong."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {name: np.array(z[name]) for name in _ARRAYS}
    if meta.get("format") != FORMAT or meta.get("key") != key:
        raise ValueError("the entry's stored key or format is not its name's")
    if _digest(arrays) != meta.get("sha256"):
        raise ValueError("the arrays' SHA-256 does not match the one stored with them")
    V, F = arrays["verts"], arrays["faces"]
    c = meta["cell"]
    a = float(c["period"])
    if (V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0
            or arrays["wall_of_face"].shape != (len(F),) or arrays["canon"].shape != (len(V),)
            or arrays["shift"].shape != (len(V), 3) or not np.isfinite(V).all()
            or F.min() < 0 or F.max() >= len(V)):
        raise ValueError("the arrays' shapes or values are not a cell mesh's")
    import manifold3d as m3d

    man = m3d.Manifold(m3d.Mesh64(vert_properties=np.ascontiguousarray(V), tri_verts=F.astype(np.uint64)))
    if man.status() != m3d.Error.NoError or man.num_tri() != len(F):
        raise ValueError(f"the mesh is not a valid closed solid (manifold3d {man.status().name})")
    if not math.isclose(man.volume(), float(c["volume"]), rel_tol=1e-9, abs_tol=1e-12):
        raise ValueError(f"the mesh's volume {man.volume():.9g} mm^3 is not the stored {c['volume']:.9g}")
    canon, shift = arrays["canon"], arrays["shift"]
    if canon.min() < 0 or canon.max() >= len(V) or not np.array_equal(V, V[canon] + a * shift):
        raise ValueError("the cell's + walls are not its - walls shifted by a period")
    cell = tpms.TpmsCell(**c, **arrays, decimation=meta["decimation"])
    return cell, meta["solve"]


def cached_cell_for(kind: str, form: str, period: float, porosity, isovalue, chord_tolerance_mm: float,
                    decimate: bool = True) -> tuple["tpms.TpmsCell", dict]:
    """:func:`tpms._cell_for` through the persistent cache: ``(cell, solve)`` with ``solve["cache"]``
    the cache's record (``status`` hit, miss, recomputed or off; ``path``; ``reason`` when an entry
    was not usable or could not be written)."""
    d = cache_dir()
    if d is None:
        cell, solve = tpms._cell_for(kind, form, period, porosity, isovalue, chord_tolerance_mm, decimate)
        return cell, {**solve, "cache": {"status": "off", "variable": ENV}}
    key = cell_key(kind, form, period, porosity, isovalue, chord_tolerance_mm, decimate)
    path = d / f"{key}.npz"
    record: dict = {"path": str(path), "key": key}
    if path.exists():
        try:
            cell, solve = _load(path, key)
            return cell, {**solve, "cache": {**record, "status": "hit"}}
        except Exception as exc:       # any failure to read or check: recomputed, never trusted
            record.update(status="recomputed", reason=f"{type(exc).__name__}: {exc}")
    else:
        record["status"] = "miss"
    cell, solve = tpms._cell_for(kind, form, period, porosity, isovalue, chord_tolerance_mm, decimate)
    failed = _store(path, key, cell, solve)
    if failed:
        record["write_failed"] = failed
    return cell, {**solve, "cache": record}


def cell_for_settings(settings) -> tuple["tpms.TpmsCell", dict]:
    """:func:`tpms.cell_for_settings` through the persistent cache."""
    return cached_cell_for(*tpms.cell_args(settings))
