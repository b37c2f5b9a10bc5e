"""Case reports and the study summary: figures, tables and self-contained HTML pages.

Per case (``results/{case}/report/``):

* ``figures/{stage}/{figure}.png``: renders of each stage from standard views (original, mirror
  over repair, repair, prosthesis in place, scaffold, a cut-away section through the scaffold),
  the symmetry plane over the model, an axial CT slice with the bone-mask contour, and a bar chart
  of the porosities. Every figure is optional: :func:`case_figures` makes those whose artefacts
  exist (a mask-input case has no CT, a case without a defect has no repair, ...).
* ``tables/{table}.html``: mesh QA, symmetry plane, porosity, segmentation and provenance tables
  (:func:`case_tables`), one small self-contained page each (Snakemake's report shows HTML).
* ``index.html``: one self-contained page (relative ``<img>`` links, inline CSS, the tables) that
  opens without Snakemake (:func:`write_case_report`).

The Snakemake rule marks ``figures/`` and ``tables/`` for ``snakemake --report`` with
``patterns=["{stage}/{figure}.png"]``: category = case, subcategory = stage.

Study (:func:`study_summary`): one CSV row per case with its key numbers (volumes, porosities,
repair distances, symmetry RMS, segmentation, stage times and peak memory), plots across
patients, and an HTML page. A case that failed is a row too: its status, the failed stage and the
last ERROR lines of its logs (``logs/{case}/*.log``), or the rule named in Snakemake's own log when
the stage died without writing an error (killed for memory, say). It only reads what exists, so it
runs after ``snakemake --keep-going`` whatever failed: the workflow calls
:func:`write_study_summary` from its ``onsuccess`` and ``onerror`` handlers.

Everything renders headless (matplotlib Agg, :mod:`mandible_scaffold.report.render`). Files are written
atomically; a case report is built in a temporary sibling folder and moved into place.
"""

from __future__ import annotations

import csv
import html
import json
import logging
import math
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from mandible_scaffold.errors import ConfigError, InputError
from mandible_scaffold.outputs import default_mode

log = logging.getLogger(__name__)

#: Artefacts a case report can use: name -> file under ``results/{case}/``.
ARTEFACTS: dict[str, str] = {
    "original": "original.stl", "original_qa": "original.qa.json",
    "mirror": "mirror.stl", "mirror_qa": "mirror.qa.json",
    "repair": "repair.stl", "repair_qa": "repair.qa.json",
    "prosthesis": "prosthesis.stl", "prosthesis_qa": "prosthesis.qa.json",
    "scaffold": "scaffold.stl", "scaffold_qa": "scaffold.qa.json", "scaffold_arrays": "scaffold.mesh.npz",
    "ct": "ct.nrrd", "mask": "mandible_mask.nrrd",
    "segmentation": "segmentation.json", "plane": "plane.json", "metrics": "metrics.json",
    "provenance": "provenance.json",
    "print_scaffold": "print/{case}_scaffold.stl", "print_prosthesis": "print/{case}_prosthesis.stl",
    "print_3mf": "scaffold.3mf",
}

#: The files to send to the printer (the export stage's), named in the check box with size and SHA-256.
PRINT_FILES = ("print_scaffold", "print_prosthesis", "print_3mf")

#: Meshes in pipeline order (QA table rows, study volumes).
MESHES = ("original", "mirror", "repair", "prosthesis", "scaffold")

#: Figures: name -> (stage = subfolder and report subcategory, file stem, title, caption).
FIGURES: dict[str, tuple[str, str, str, str]] = {
    "ct": ("segmentation", "ct_slice", "CT slice with the bone mask",
           "Axial CT slice through the largest cross-section of the mandible mask (bone window), "
           "with the mask contour in red. Radiological convention: anterior up, the patient's right "
           "on the image left."),
    "original": ("reconstruction", "original", "Reconstructed mandible",
                 "The mandible surface from marching cubes (original.stl) from the front, the patient's "
                 "left and above, in LPS millimetres."),
    "symmetry": ("repair", "symmetry_plane", "Mid-sagittal symmetry plane",
                 "The automatically found symmetry plane (translucent red) over the model it was fitted to."),
    "mirror": ("repair", "mirror_over_repair", "Mirror model over the repair",
               "The mirror image of the model across the symmetry plane (translucent red) over the "
               "repair model (grey): where they differ, the repair departs from pure mirroring."),
    "repair": ("repair", "repair", "Repair model",
               "The repaired mandible: the healthy side mirrored into the defect, merged and smoothed."),
    "prosthesis": ("prosthesis", "prosthesis", "Prosthesis in place",
                   "The prosthesis (blue) cut from the repair model, in place in the original mandible (grey)."),
    "scaffold": ("scaffold", "scaffold", "Porous scaffold",
                 "The scaffold: the prosthesis minus a Cartesian lattice of orthogonal cylinders."),
    "section": ("scaffold", "section", "Cut-away section through the scaffold",
                "Cross-section of the scaffold through the centre of its bounding box: struts filled, "
                "pores as holes."),
    "porosity": ("metrics", "porosity", "Porosity by method",
                 "Porosity of the scaffold by method, in percent: theoretical (paper's closed form, exact "
                 "union of cylinders, polygonal cylinders), practical (mesh volumes) and physical (weighed "
                 "prints), against the 50-90 % target band."),
}

#: Porosity keys of metrics.json (dotted paths; values are fractions) -> bar label.
POROSITY_KEYS = {
    "porosity.theoretical_paper": "theoretical (paper)",
    "porosity.theoretical_exact": "theoretical (exact)",
    "porosity.theoretical_polygonal": "theoretical (polygonal)",
    "porosity.practical": "practical (mesh)",
    "porosity.physical": "physical (weighed)",
}

POROSITY_TARGET = (50.0, 90.0)

_PANEL_PX = 420
_GREY = (0.78, 0.78, 0.76, 1.0)
_RED = (0.90, 0.15, 0.10, 0.40)
_BLUE = (0.15, 0.40, 0.90, 1.0)

STUDY_DIR = "_study"


# --------------------------------------------------------------------------- reading artefacts


def artefact_paths(case_id: str, names: Iterable[str] | None = None, results: str | os.PathLike = "results"
                   ) -> dict[str, str]:
    """``{name: "results/{case}/<file>"}`` for ``names`` (all of :data:`ARTEFACTS` by default):
    named inputs of the report rule."""
    names = list(ARTEFACTS) if names is None else list(names)
    unknown = [n for n in names if n not in ARTEFACTS]
    if unknown:
        raise ConfigError(f"report: unknown artefact(s) {unknown}; known: {sorted(ARTEFACTS)}")
    return {n: str(Path(results) / case_id / ARTEFACTS[n].format(case=case_id)) for n in names}


def existing_artefacts(case_dir: str | os.PathLike) -> dict[str, Path]:
    """The artefacts of :data:`ARTEFACTS` present in a case folder."""
    case_dir = Path(case_dir)
    files = {n: case_dir / f.format(case=case_dir.name) for n, f in ARTEFACTS.items()}
    return {n: f for n, f in files.items() if f.is_file()}


def print_files(artefacts: Mapping[str, str | os.PathLike | None], sha256: bool = True) -> list[dict] | None:
    """``[{"name", "path", "bytes", "sha256"}, ...]`` of the :data:`PRINT_FILES` present, or None
    when the case has no defect (no plane and no metrics among the artefacts: nothing to print).
    ``sha256`` False: without the hash (the console's list)."""
    import hashlib

    if not any(artefacts.get(n) for n in ("plane", "metrics", *PRINT_FILES)):
        return None
    out = []
    for name in PRINT_FILES:
        path = artefacts.get(name)
        if path is None or not Path(path).is_file():
            continue
        entry = {"name": name, "path": str(path), "bytes": Path(path).stat().st_size}
        if sha256:
            h = hashlib.sha256()
            with open(path, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
            entry["sha256"] = h.hexdigest()
        out.append(entry)
    return out


def case_outcome(case_dir: str | os.PathLike, row: Mapping | None = None) -> str:
    """The console's line about one case at the end of a run: the verdict of its check box, the
    report's path and the print files with their sizes; for a case without a report its status
    from the study summary ``row`` (failed at a stage, or incomplete)."""
    from mandible_scaffold.checks import case_warnings, segmentation_quality, verdict

    case_dir = Path(case_dir)
    index = case_dir / "report" / "index.html"
    if not index.is_file():
        row = row or {}
        what = (f"failed at {row.get('failed_stage')}" if row.get("status") == "failed"
                else "no report yet (the run stopped before report_case)")
        return f"case {case_dir.name}: {what}; see logs/{case_dir.name}/ and the study summary"
    artefacts = existing_artefacts(case_dir)
    prov = read_json(artefacts.get("provenance")) or {}
    accept = (prov.get("config") or {}).get("accept_warnings") or ()
    quality = segmentation_quality(read_json(artefacts.get("segmentation"))) if "segmentation" in artefacts else None
    files = print_files(artefacts, sha256=False)
    _, sentence = verdict(case_warnings(case_dir), accept, quality, files)
    listed = ("; print files: " + ", ".join(f"{f['path']} ({_size(f['bytes'])})" for f in files)) if files else ""
    return f"case {case_dir.name}: {sentence} Report: {index}{listed}"


def _size(n_bytes: int) -> str:
    return f"{n_bytes / 1e6:.1f} MB" if n_bytes >= 1e5 else f"{n_bytes / 1e3:.1f} kB"


def read_json(path: str | os.PathLike | None, problems: list[str] | None = None) -> dict | None:
    """A JSON object, or None when the file is missing or unreadable (noted in ``problems``)."""
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        if problems is not None:
            problems.append(f"{path}: not readable as JSON ({exc})")
        return None
    if not isinstance(data, dict):
        if problems is not None:
            problems.append(f"{path}: expected a JSON object, got {type(data).__name__}")
        return None
    return data


def lookup(data: Mapping | None, dotted: str):
    """``data["a.b"]``, else ``data["a"]["b"]``, else None (also for a non-mapping on the way)."""
    if not isinstance(data, Mapping):
        return None
    if dotted in data:
        return data[dotted]
    obj = data
    for part in dotted.split("."):
        if not isinstance(obj, Mapping) or part not in obj:
            return None
        obj = obj[part]
    return obj


def number(value) -> float | None:
    """A finite float, or None (for None, NaN, text, booleans, mappings without a value)."""
    if isinstance(value, Mapping):  # e.g. porosity.physical = {"physical": 0.62, "mass_...": ...}
        for key in ("value", "porosity", "physical"):
            if key in value:
                return number(value[key])
        return None
    if isinstance(value, bool) or value is None:
        return None
    try:
        val = float(value)
    except (TypeError, ValueError):
        return None
    return val if math.isfinite(val) else None


def porosities(metrics: Mapping | None) -> dict[str, float]:
    """``{label: porosity in %}`` of the porosity keys present (and not null) in metrics.json;
    keys are looked up as ``porosity.<name>`` (flat or nested) and then as ``<name>``."""
    out = {}
    for key, label in POROSITY_KEYS.items():
        val = number(lookup(metrics, key))
        if val is None:
            val = number(lookup(metrics, key.split(".", 1)[1]))
        if val is not None:
            out[label] = 100.0 * val
    return out


def plane_info(plane: Mapping | None) -> dict:
    """Symmetry plane fields read defensively: ``point``, ``normal`` (3-vectors or None),
    ``rms_mm`` (``rms_asymmetry_mm``, else ``rms_mm``), ``confidence``, and the other scalars."""
    if not isinstance(plane, Mapping):
        return {}

    def vec(v):
        try:
            a = np.asarray(v, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return None
        return a.tolist() if a.size == 3 and np.all(np.isfinite(a)) else None

    rms = next((number(plane.get(k)) for k in ("rms_asymmetry_mm", "rms_mm") if number(plane.get(k)) is not None),
               None)
    out = {"point": vec(plane.get("point")), "normal": vec(plane.get("normal")), "rms_mm": rms,
           "confidence": number(plane.get("confidence"))}
    for k in ("rms_all_mm", "inlier_fraction", "glide_deg", "n_points", "method", "plane_method"):
        if k in plane and (number(plane[k]) is not None or isinstance(plane[k], str)):
            out[k] = plane[k]
    if isinstance(plane.get("branch"), Mapping):   # mirror or hole filling, and by what margin
        out["branch"] = dict(plane["branch"])
    if isinstance(plane.get("hole_fill"), Mapping):   # what bridged a gap across the midline
        out["hole_fill"] = dict(plane["hole_fill"])
    if isinstance(plane.get("uncertainty"), Mapping):   # the plane's spread at the rebuilt bone
        out["uncertainty"] = {k: number(v) for k, v in plane["uncertainty"].items() if number(v) is not None}
    return out


def _load_mesh(path, arrays=None):
    """A stage mesh; ``arrays``: its indexed copy (``scaffold.mesh.npz``), read instead of welding."""
    import trimesh

    if str(path).lower().endswith(".stl"):
        # the stages' binary STLs read as arrays (welded by bit-identical corners, as written):
        # trimesh's processing of a fine scaffold's millions of triangles took over a minute
        from mandible_scaffold.meshqa import read_stl_welded

        try:
            v, f = read_stl_welded(path, arrays=arrays)
            mesh = trimesh.Trimesh(v.astype(np.float64), np.array(f), process=False)
        except InputError:
            mesh = trimesh.load(str(path), force="mesh")
    else:
        mesh = trimesh.load(str(path), force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: no triangles in the mesh file")
    return mesh


# --------------------------------------------------------------------------- figures


def figure_path(out_dir: str | os.PathLike, name: str) -> Path:
    stage, stem, _, _ = FIGURES[name]
    return Path(out_dir) / "figures" / stage / f"{stem}.png"


class _Figures:
    """What :func:`case_figures` draws with: the artefacts present, each mesh read once, the figures
    made so far, and the problems noted."""

    def __init__(self, artefacts, out_dir, problems: list[str], panel_px: int):
        self.have = {n: Path(p) for n, p in artefacts.items() if p is not None and Path(p).is_file()}
        self.out_dir, self.problems, self.panel_px = out_dir, problems, panel_px
        self.meshes: dict = {}
        self.made: dict[str, Path] = {}

    def mesh(self, name):
        if name not in self.meshes:
            self.meshes[name] = _load_mesh(self.have[name], arrays=self.have.get(f"{name}_arrays"))
        return self.meshes[name]

    @property
    def base(self) -> str:
        """The model the plane and the mirror are drawn over: the repair, else the original."""
        return "repair" if "repair" in self.have else "original"

    def attempt(self, name, needs, make) -> None:
        """``make(path)`` when every artefact of ``needs`` exists; a failure is noted, not raised."""
        if not all(n in self.have for n in needs):
            return
        path = figure_path(self.out_dir, name)
        try:
            make(path)
        except Exception as exc:  # noqa: BLE001 - a report notes what it could not draw
            log.warning("report figure %s not made: %s", name, exc)
            self.problems.append(f"figure '{name}' not made: {exc}")
            return
        self.made[name] = path


def case_figures(artefacts: Mapping[str, str | os.PathLike], out_dir: str | os.PathLike,
                 problems: list[str] | None = None, panel_px: int = _PANEL_PX) -> dict[str, Path]:
    """Make the figures whose artefacts exist, under ``out_dir/figures/{stage}/``.

    ``artefacts``: ``{name: path}`` with names of :data:`ARTEFACTS`; missing names or files mean
    "this stage did not run", and their figures are skipped. A figure that cannot be made (a
    corrupt file, a plane that misses the mesh) is noted in ``problems`` and skipped, so one bad
    artefact does not take the rest of the report with it.

    Returns ``{figure name: PNG path}`` in :data:`FIGURES` order.
    """
    from mandible_scaffold.report import render

    problems = [] if problems is None else problems
    f = _Figures(artefacts, out_dir, problems, panel_px)
    metrics = read_json(f.have.get("metrics"), problems)
    plane = plane_info(read_json(f.have.get("plane"), problems))
    f.attempt("ct", ("ct", "mask"), lambda p: _ct_figure(f, p))
    f.attempt("original", ("original",), lambda p: render.render_mesh(
        f.mesh("original"), p, views=("front", "side", "top"), title="original.stl", size_px=panel_px,
        colors=[_GREY]))
    if "plane" in f.have and ("original" in f.have or "repair" in f.have):
        f.attempt("symmetry", ("plane",), lambda p: _symmetry_figure(f, plane, p))
    if "repair" in f.have or "original" in f.have:
        f.attempt("mirror", ("mirror",), lambda p: render.render_mesh(
            [f.mesh(f.base), f.mesh("mirror")], p, views=("front", "top", "oblique"),
            title=f"mirror.stl over {f.base}.stl", size_px=panel_px, colors=[_GREY, _RED],
            labels=[f"{f.base}.stl", "mirror.stl"]))
    f.attempt("repair", ("repair",), lambda p: render.render_mesh(
        f.mesh("repair"), p, views=("front", "side", "top"), title="repair.stl", size_px=panel_px,
        colors=[_GREY]))
    f.attempt("prosthesis", ("prosthesis",), lambda p: _prosthesis_figure(f, p))
    f.attempt("scaffold", ("scaffold",), lambda p: _scaffold_figure(f, p))
    f.attempt("section", ("scaffold",), lambda p: section_figure(f.mesh("scaffold"), p))
    if metrics is not None and porosities(metrics):
        f.attempt("porosity", ("metrics",), lambda p: _porosity_figure(metrics, p))
    return f.made


def _ct_figure(f: _Figures, path) -> None:
    from mandible_scaffold.ct.volume import load_nrrd
    from mandible_scaffold.report import render

    info = render.render_ct_slice(load_nrrd(f.have["ct"]), path, mask=load_nrrd(f.have["mask"]),
                                  title="CT with mandible mask", crop_to_mask=True, size_px=620)
    if info["mask_pixels"] == 0:
        f.problems.append("CT figure: the mask is empty on the shown slice")


def _symmetry_figure(f: _Figures, plane: Mapping, path) -> None:
    from mandible_scaffold.report import render

    if plane.get("point") is None or plane.get("normal") is None:
        raise InputError("plane.json has no usable 'point' and 'normal'")
    slab = plane_slab(f.mesh(f.base), plane["point"], plane["normal"])
    title = "symmetry plane"
    if plane.get("rms_mm") is not None:
        title += f": RMS asymmetry {plane['rms_mm']:.2f} mm"
    if plane.get("confidence") is not None:
        title += f", confidence {plane['confidence']:.2f}"
    render.render_mesh([f.mesh(f.base), slab], path, views=("front", "top", "oblique"), title=title,
                       size_px=f.panel_px, colors=[_GREY, _RED], labels=[f"{f.base}.stl", "plane"])


def _prosthesis_figure(f: _Figures, path) -> None:
    from mandible_scaffold.report import render

    if "original" in f.have:
        render.render_mesh([f.mesh("original"), f.mesh("prosthesis")], path,
                           views=("front", "top", "oblique"), title="prosthesis.stl in original.stl",
                           size_px=f.panel_px, colors=[_GREY, _BLUE], labels=["original.stl", "prosthesis.stl"])
    else:
        render.render_mesh(f.mesh("prosthesis"), path, views=("front", "top", "oblique"),
                           title="prosthesis.stl", size_px=f.panel_px, colors=[_BLUE])


def _scaffold_figure(f: _Figures, path) -> None:
    from mandible_scaffold.report import render

    m, colour = f.mesh("scaffold"), [(0.85, 0.80, 0.62, 1.0)]
    if len(m.faces) <= render.MAX_DISPLAY_FACES:
        render.render_mesh(m, path, views=("oblique", "front", "top"), title="scaffold.stl", size_px=f.panel_px,
                           colors=colour)
        return
    # a decimated fine lattice shows channels that are not there (moire of the clustering grid):
    # the whole part only as an outline, the channels in a full-resolution detail
    overview = render.display_mesh(f.have["scaffold"], arrays=f.have.get("scaffold_arrays"))
    detail, half = scaffold_detail(m)
    render.render_panels([{"meshes": [overview], "view": "oblique", "name": "oblique, decimated"},
                          {"meshes": [detail], "view": "front", "name": "front, detail", "backfaces": "show"},
                          {"meshes": [detail], "view": "top", "name": "top, detail", "backfaces": "show"}],
                         path, title=f"scaffold.stl ({len(m.faces):,} triangles): the part decimated, the detail a "
                                     f"{2 * half:.0f} mm cube at its centre at full resolution",
                         size_px=f.panel_px, colors=colour)


def _porosity_figure(metrics: Mapping, path) -> None:
    from mandible_scaffold.report import render

    values = porosities(metrics)
    if not values:
        raise InputError("metrics.json has no porosity values (porosity.theoretical_paper, ...)")
    render.render_bar_chart(values, path, ylabel="porosity (%)", title="Porosity by method",
                            targets=POROSITY_TARGET, fmt="{:.1f} %")


def plane_slab(mesh, point, normal, thickness_mm: float = 0.4):
    """A thin closed box in the plane through ``point`` with ``normal``, as large as the mesh
    (for drawing a plane with :func:`render.render_mesh`)."""
    import trimesh

    n = np.asarray(normal, dtype=float)
    n /= np.linalg.norm(n)
    p = np.asarray(point, dtype=float)
    centre = np.asarray(mesh.bounds, dtype=float).mean(axis=0)
    centre = centre - np.dot(centre - p, n) * n
    size = 1.15 * float(np.linalg.norm(np.ptp(np.asarray(mesh.bounds), axis=0)))
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    a = np.cross(n, helper)
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    frame = np.eye(4)
    frame[:3, 0], frame[:3, 1], frame[:3, 2], frame[:3, 3] = a, b, n, centre
    return trimesh.creation.box(extents=(size, size, thickness_mm), transform=frame)


def scaffold_detail(mesh, max_faces: int | None = None):
    """``(piece, half side mm)``: the scaffold's faces, at full resolution, in a cube about the
    vertex nearest its vertex centroid, sized to hold about ``max_faces`` (default half the
    display budget) at the mesh's mean face density, at least 2 mm across."""
    from mandible_scaffold.report import render

    target = render.MAX_DISPLAY_FACES // 2 if max_faces is None else max_faces
    V = np.asarray(mesh.vertices)
    extent = np.ptp(V, axis=0)
    side = max(2.0, float(np.cbrt(np.prod(np.maximum(extent, 1e-6)) * target / len(mesh.faces))))
    centre = V[int(np.argmin(np.linalg.norm(V - V.mean(axis=0), axis=1)))]
    return render.crop_to_box(mesh, centre, 0.5 * side), 0.5 * side


def section_figure(mesh, path, normals: Sequence[Sequence[float]] = ((0, 0, 1), (0, 1, 0), (1, 0, 0))) -> dict:
    """Cut-away of ``mesh`` through the centre of its bounding box: an axial plane, or the first
    of ``normals`` whose plane cuts it."""
    from mandible_scaffold.report import render

    centre = np.asarray(mesh.bounds, dtype=float).mean(axis=0)
    last = None
    for nrm in normals:
        try:
            return render.render_section(mesh, path, centre, nrm, title="scaffold cut-away section")
        except InputError as exc:
            last = exc
    raise last


# --------------------------------------------------------------------------- tables


def _fmt(value, digits: int = 2) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        if value != 0 and (abs(value) >= 1e6 or abs(value) < 10 ** -digits):
            return f"{value:.3g}"
        return f"{value:,.{digits}f}"
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, float) for v in value) and len(value) <= 4:
            return "(" + ", ".join(_fmt(v, digits) for v in value) + ")"
        return ", ".join(_fmt(v, digits) for v in value)
    return str(value)


def case_tables(artefacts: Mapping[str, str | os.PathLike], provenance: Mapping | None = None,
                problems: list[str] | None = None) -> dict[str, dict]:
    """Tables of a case from its JSON artefacts, those that exist:
    ``{name: {"title", "columns", "rows" (lists of display strings), "note"}}``.

    ``qa`` (one row per mesh from ``*.qa.json``), ``symmetry`` (``plane.json``), ``porosity``
    (``metrics.json``), ``segmentation`` (``segmentation.json``), ``provenance`` (``provenance``
    or ``provenance.json``: versions, hashes, per-stage time and memory).
    """
    problems = [] if problems is None else problems
    have = {n: Path(p) for n, p in artefacts.items() if p is not None and Path(p).is_file()}
    tables: dict[str, dict] = {}

    rows = []
    for m in MESHES:
        qa = read_json(have.get(f"{m}_qa"), problems)
        if qa is None:
            continue
        genus = qa.get("genus")
        rows.append([f"{m}.stl", _fmt(qa.get("watertight")), _fmt(qa.get("shells")),
                     _fmt(genus if not isinstance(genus, list) or len(genus) <= 6 else genus[:6] + ["…"]),
                     _fmt(number(qa.get("volume_mm3")), 1), _fmt(number(qa.get("area_mm2")), 1),
                     _fmt(qa.get("n_faces")), _fmt(qa.get("manifold"))])
    if rows:
        tables["qa"] = {"title": "Mesh quality", "columns": ["mesh", "watertight", "shells", "genus",
                                                              "volume (mm³)", "area (mm²)", "faces", "manifold"],
                        "rows": rows, "note": "From the *.qa.json files written by each stage."}

    plane = plane_info(read_json(have.get("plane"), problems))
    if plane:
        rows = [["point (mm, LPS)", _fmt(plane.get("point"))], ["normal", _fmt(plane.get("normal"), 3)],
                ["RMS asymmetry (mm)", _fmt(plane.get("rms_mm"), 3)], ["confidence", _fmt(plane.get("confidence"), 3)]]
        labels = {"rms_all_mm": "RMS of all residuals (mm)", "inlier_fraction": "inlier fraction",
                  "glide_deg": "glide (deg)", "n_points": "points used", "method": "repair method",
                  "plane_method": "plane (fitted or given)"}
        rows += [[labels[k], _fmt(plane[k], 3)] for k in labels if k in plane]
        if "branch" in plane:
            rows += [["repair branch", str(plane["branch"].get("method"))],
                     ["mirror covers the cuts by (mm; negative: they cross the plane)",
                      _fmt(plane["branch"].get("margin_mm"), 2)]]
        if "hole_fill" in plane:
            hf = plane["hole_fill"]
            how = str(hf.get("method"))
            if hf.get("fell_back_to_loft"):
                how += f" (shape_model could not be built: {hf['fell_back_to_loft']})"
            elif hf.get("method") == "shape_model":
                how += f" ({hf.get('shape_model_fit')}" + (
                    f": {hf['atlas_shapes']} shapes, {hf.get('atlas_skipped') or 0} skipped" if hf.get("atlas_shapes")
                    else "") + ")"
            rows.append(["gap across the midline bridged by", how])
        unc_labels = {"plane_spread_mm": "plane spread at the rebuilt bone (mm, jackknife)",
                      "stump_misfit_mm": "mirror misfit on the stumps (mm)",
                      "section_difference_mm": "difference of the two sides' sections at the cuts (mm)",
                      "predicted_error_mm": "predicted repair error (mm; ranks cases, not calibrated)"}
        rows += [[label, _fmt(plane["uncertainty"][k], 2)] for k, label in unc_labels.items()
                 if k in plane.get("uncertainty", {})]
        tables["symmetry"] = {"title": "Symmetry plane", "columns": ["quantity", "value"], "rows": rows,
                              "note": "From plane.json (mid-sagittal plane used for mirroring)."}
        tables.update(resection_table(read_json(have.get("plane"))))
    from mandible_scaffold.report.stump_tables import stump_tables   # #28: posture, cut faces at the stumps

    tables.update(stump_tables(read_json(have.get("plane")), read_json(have.get("prosthesis_qa"))))

    metrics = read_json(have.get("metrics"), problems)
    if metrics is not None:
        values = porosities(metrics)
        rows = [[label, _fmt(values.get(label), 2) + (" %" if label in values else "")]
                for label in POROSITY_KEYS.values()]
        for key, label in (("pore_size_mm", "pore size (mm)"), ("strut_width_mm", "strut width (mm)"),
                           ("radius_mm", "cylinder radius r (mm)"), ("spacing_mm", "spacing t (mm)")):
            val = number(lookup(metrics, f"porosity.{key}"))
            val = number(lookup(metrics, key)) if val is None else val
            if val is not None:
                rows.append([label, _fmt(val, 3)])
        tables["porosity"] = {"title": "Porosity", "columns": ["quantity", "value"], "rows": rows,
                              "note": "From metrics.json; – where the stage did not compute it."}
        pmap = metrics.get("porosity_map")      # #30: a graded TPMS scaffold's porosity by band
        if pmap:
            rows = [[f"{b['distance_mm'][0]:.1f}-" + ("" if b["distance_mm"][1] is None else f"{b['distance_mm'][1]:.1f}"),
                     _fmt(100.0 * b["porosity_design"], 1), _fmt(None if b["porosity_mesh"] is None
                                                                 else 100.0 * b["porosity_mesh"], 1),
                     _fmt(b["prosthesis_volume_mm3"], 0)] for b in pmap]
            tables["porosity_map"] = {
                "title": "Porosity map (graded)", "rows": rows,
                "columns": ["distance from the cut faces (mm)", "design (%)", "mesh (%)", "prosthesis (mm³)"],
                "note": "From metrics.json porosity_map: each band's porosity from exact mesh volumes of the "
                        "scaffold and prosthesis cut by planes parallel to the cut faces."}

    seg = read_json(have.get("segmentation"), problems)
    if seg is not None:
        rows = [[k, _fmt(seg[k], 1)] for k in ("method", "voxels", "volume_mm3", "spacing_mm", "source", "label")
                if k in seg]
        tables["segmentation"] = {"title": "Segmentation", "columns": ["quantity", "value"], "rows": rows,
                                  "note": "From segmentation.json."}

    prov = provenance if provenance is not None else read_json(have.get("provenance"), problems)
    if prov:
        tables["provenance"] = _provenance_table(prov)
    return tables


def resection_table(plane: Mapping | None) -> dict:
    """``{"resection": table}`` of the cuts the repair placed for ``defect.arch`` (plane.json's
    ``arch`` and ``resection_planes``: arc length, point, normal, LPS mm); empty for planes given."""
    cuts = (plane or {}).get("resection_planes") if isinstance(plane, Mapping) else None
    if not cuts:
        return {}
    arch = plane.get("arch") or {}
    rows = [[f"cut {k + 1} at {_fmt(c.get('arc_mm'), 1)} mm of arc"
             + (f" (asked {c['arc_asked_mm']:g}; moved {c['moved_onto_stump_mm']:g} mm onto the stump, the bone "
                "there being already missing)" if number(c.get("moved_onto_stump_mm")) else ""),
             ", ".join(_fmt(x, 2) for x in c.get("point", ())), ", ".join(_fmt(x, 4) for x in c.get("normal", ()))]
            for k, c in enumerate(cuts)]
    span = (f"{arch.get('from_mm', 0):g}..{arch['to_mm']:g}" if arch.get("to_mm") is not None
            else f"{arch.get('from_mm', 0):g} mm to the condyle")
    return {"resection": {"title": "Resection planes placed on the arch", "columns": ["cut", "point (LPS mm)", "normal"],
                          "rows": rows,
                          "note": f"defect.arch side {arch.get('side')}, {span} mm from the symphysis; the cuts are "
                                  f"perpendicular to the arch (the arch reaches {_fmt(arch.get('extent_mm'), 0)} mm "
                                  "on each side). From plane.json; copy them into defect.planes to fix them."}}


def _provenance_table(prov: Mapping) -> dict:
    from mandible_scaffold.report.provenance import stage_peak_mb

    rows = [["config SHA-256", str(prov.get("config_sha256", "–"))]]
    inp = prov.get("input") or {}
    rows.append(["input SHA-256", f"{inp.get('sha256', '–')} ({inp.get('files', 0)} files, "
                                  f"{_fmt(number(inp.get('bytes')) and number(inp.get('bytes')) / 1e6, 1)} MB)"])
    sw = prov.get("software") or {}
    for k, v in sw.items():
        if k == "platform" and isinstance(v, Mapping):
            v = f"{v.get('platform', '')} ({v.get('machine', '')}, {v.get('cpu_count', '?')} CPUs)"
        rows.append([k, _fmt(v)])
    bench = (prov.get("benchmarks") or {}).get("stages") or {}
    for stage, b in bench.items():
        limit = f" of mem_mb {_mb(b.get('mem_mb'))}" if number(b.get("mem_mb")) is not None else ""
        rows.append([f"stage {stage}", f"{_fmt(number(b.get('s')), 1)} s, peak RSS {_mb(stage_peak_mb(b))}{limit}"])
    total = (prov.get("benchmarks") or {}).get("total") or {}
    if bench:
        rows.append(["all stages", f"{_fmt(number(total.get('s')), 1)} s, peak RSS {_mb(total.get('max_rss_mb'))}"])
    if prov.get("created_utc"):
        rows.append(["recorded (UTC)", str(prov["created_utc"])])
    return {"title": "Provenance", "columns": ["item", "value"], "rows": rows,
            "note": "Software versions, hashes of the case settings and input data, stage times and peak "
                    "memory (the larger of Snakemake's benchmark max_rss and the stage's own ru_maxrss) "
                    "beside each job's resources.mem_mb."}


def _mb(value) -> str:
    return "not measured" if number(value) is None else f"{number(value):,.0f} MB"


# --------------------------------------------------------------------------- HTML

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:1.5em auto;max-width:1400px;
color:#222;padding:0 1em;line-height:1.4}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
figure{margin:1em 0 1.5em 0} figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.9em;color:#444;max-width:70em}
table{border-collapse:collapse;font-size:.88em;margin:.5em 0} th,td{border:1px solid #ccc;padding:.25em .6em;
text-align:left;vertical-align:top} th{background:#f0f0f0} td.num{text-align:right;font-variant-numeric:tabular-nums}
.note{font-size:.85em;color:#555} .problems{background:#fff4e5;border:1px solid #f0b86e;padding:.5em 1em}
.failed{background:#fde8e8} .incomplete{background:#fff6db} pre{white-space:pre-wrap;font-size:.8em;margin:0}
nav a{margin-right:1em} code{font-size:.9em}
.check{border:2px solid #c62828;background:#fff8f6;padding:.4em 1em .6em 1em;margin:1em 0}
.check.clear{border-color:#2e7d32;background:#f3faf3} .check.notes{border-color:#e0a100;background:#fffbf0}
.check h2{margin-top:.3em;border:none}
tr.serious td{background:#fde8e8;font-weight:600} tr.accepted td{background:#fff6db}
"""


def _page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>\n<body>\n{body}\n</body></html>\n")


_NUMERIC = re.compile(r"^[-+]?[\d,]*\.?\d+(e[-+]?\d+)?( ?(%|s|MB|mm.*))?$")


def table_html(table: Mapping, row_classes: Sequence[str] | None = None, raw_columns: Sequence[int] = ()) -> str:
    """An HTML table of :func:`case_tables` form (cells escaped, numbers right-aligned)."""
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in table["columns"])
    lines = [f"<table><thead><tr>{head}</tr></thead><tbody>"]
    for i, row in enumerate(table["rows"]):
        cls = f' class="{row_classes[i]}"' if row_classes and row_classes[i] else ""
        cells = []
        for j, cell in enumerate(row):
            text = str(cell)
            if j in raw_columns:
                cells.append(f"<td>{text}</td>")
            else:
                num = ' class="num"' if j > 0 and _NUMERIC.match(text) else ""
                cells.append(f"<td{num}>{html.escape(text)}</td>")
        lines.append(f"<tr{cls}>{''.join(cells)}</tr>")
    lines.append("</tbody></table>")
    if table.get("note"):
        lines.append(f"<p class=\"note\">{html.escape(table['note'])}</p>")
    return "\n".join(lines)


def _write_text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.chmod(tmp, default_mode())  # mkstemp makes 0600 whatever the umask
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def check_box_html(warnings: Sequence[Mapping], accept: Iterable[str] = (), quality: Mapping | None = None,
                   files: Sequence[Mapping] | None = None) -> str:
    """The "Check before printing" box: the verdict (:func:`mandible_scaffold.checks.verdict`: ready
    to print, review N warnings, stopped), the segmentation quality score with its failed checks
    when recorded, every warning of the case (stage, severity, code, message; most pressing
    first) and the print files (``files`` of :func:`print_files`: name, size, SHA-256; None: the
    case has no defect)."""
    from mandible_scaffold.checks import SEVERITIES, severity, verdict

    accept = list(accept)
    rows = sorted(warnings, key=lambda w: SEVERITIES.index(severity(w, accept)))
    level, sentence = verdict(rows, accept, quality, files)
    css = {"ready": " clear", "review": " notes", "none": " notes", "stopped": ""}[level]
    parts = [f"<div class=\"check{css}\" id=\"check\"><h2>Check before printing</h2>",
             f"<p class=\"verdict\" data-verdict=\"{level}\"><b>{html.escape(sentence)}</b></p>"]
    if quality is not None:
        parts += _quality_html(quality)
    if rows:
        parts.append(f"<p>{len(rows)} warning(s) from the stages"
                     + (f"; accepted codes: <code>{html.escape(', '.join(accept))}</code>" if accept else "")
                     + ". What each code means and what to do: docs/warnings.md.</p>")
        label = {"serious": "SERIOUS", "accepted": "serious, accepted", "warning": "warning", "info": "info"}
        body = [[w.get("stage", "?"), label[severity(w, accept)]
                 + (f" ({w['accepted_by']})" if w.get("accepted_by") else ""), w["code"], w["message"]]
                for w in rows]
        parts.append(table_html({"columns": ["stage", "severity", "code", "message"], "rows": body},
                                [s if s in ("serious", "accepted") else "" for s in
                                 (severity(w, accept) for w in rows)]))
    elif quality is None or quality.get("passed") is not False:
        parts.append("<p>No stage of this case wrote a warning.</p>")
    if files:
        parts.append("<p><b>Print files</b> (send these to the printer; the SHA-256 identifies the file):</p>")
        parts.append(table_html({"columns": ["file", "size", "SHA-256"],
                                 "rows": [[f["path"], _size(f["bytes"]), f["sha256"]] for f in files]}))
    parts.append("</div>")
    return "\n".join(parts)


def _quality_html(quality: Mapping) -> list[str]:
    score, thr = quality.get("score"), quality.get("threshold")
    verdict = {True: "passed", False: "FAILED", None: "not judged"}[quality.get("passed")]
    parts = [f"<p><b>Segmentation quality:</b> score {html.escape(_fmt(score, 2))} "
             f"(threshold {html.escape(_fmt(thr, 2))}): {verdict}.</p>"]
    if quality.get("failed"):
        parts.append("<ul>" + "".join(
            f"<li><code>{html.escape(r['check'])}</code> = {html.escape(_fmt(r.get('value'), 3))}: "
            f"{html.escape(r.get('message', ''))}</li>" for r in quality["failed"]) + "</ul>")
    return parts


def case_index_html(case_id: str, figures: Mapping[str, Path], tables: Mapping[str, dict], out_dir: Path,
                    problems: Sequence[str] = (), artefacts: Mapping[str, str | os.PathLike] | None = None,
                    check_box: str | None = None) -> str:
    """The text of a case's index.html (figures by relative path); ``check_box``: the HTML of
    :func:`check_box_html`, shown at the top."""
    parts = [f"<h1>Case {html.escape(case_id)}</h1>",
             f"<p class=\"note\">mandible-scaffold case report, written {time.strftime('%Y-%m-%d %H:%M:%S')}. "
             f"Coordinates are LPS millimetres (x to the patient's left, y posterior, z superior).</p>"]
    if check_box:
        parts.append(check_box)
    sections = [(n, FIGURES[n][2]) for n in figures] + [(f"table-{n}", t["title"]) for n, t in tables.items()]
    parts.append("<nav>" + "".join(f"<a href=\"#{n}\">{html.escape(t)}</a>" for n, t in sections) + "</nav>")
    if problems:
        parts.append("<div class=\"problems\"><b>Not everything could be shown:</b><ul>"
                     + "".join(f"<li>{html.escape(p)}</li>" for p in problems) + "</ul></div>")
    if artefacts is not None:
        present = [n for n, p in artefacts.items() if p is not None and Path(p).is_file()]
        missing = [n for n in MESHES if n not in present]
        parts.append(f"<p class=\"note\">Stages with results: {html.escape(', '.join(present) or 'none')}."
                     + (f" Not in this case: {html.escape(', '.join(missing))}." if missing else "") + "</p>")
    parts.append(case_view_html(artefacts))
    for name, path in figures.items():
        _, _, title, caption = FIGURES[name]
        rel = Path(os.path.relpath(path, out_dir)).as_posix()
        parts.append(f"<h2 id=\"{name}\">{html.escape(title)}</h2><figure><a href=\"{html.escape(rel)}\">"
                     f"<img src=\"{html.escape(rel)}\" alt=\"{html.escape(title)}\"></a>"
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    for name, table in tables.items():
        parts.append(f"<h2 id=\"table-{name}\">{html.escape(table['title'])}</h2>{table_html(table)}")
    return _page(f"Case {case_id}", "\n".join(parts))


def case_view_html(artefacts: Mapping[str, str | os.PathLike] | None) -> str:
    """The interactive, offline 3-D view and the property-band chart (:mod:`mandible_scaffold.report.viewer`)
    of the meshes and metrics.json present; a note instead when they cannot be made, so the rest of
    the report stands."""
    from mandible_scaffold.report import viewer

    if not artefacts:
        return ""
    have = {n: str(p) for n, p in artefacts.items() if p is not None and Path(p).is_file()}
    try:
        return viewer.case_view_section(have)
    except Exception as exc:  # noqa: BLE001 - a report notes what it could not draw
        log.warning("3-D view not made: %s", exc)
        return f"<p class=\"problems\">3-D view not made: {html.escape(str(exc))}</p>"


def case_checks(artefacts: Mapping[str, str | os.PathLike], provenance: Mapping | None = None):
    """``(warnings, accepted codes, segmentation quality)`` of a case, for :func:`check_box_html`:
    the warnings of every stage JSON beside the artefacts, the case's ``accept_warnings`` from
    the provenance record's config."""
    from mandible_scaffold.checks import case_warnings, normalize, segmentation_quality

    dirs = {Path(p).parent for p in artefacts.values() if p is not None}
    case_dir = min(dirs, key=lambda d: len(d.parts)) if dirs else None
    warnings = case_warnings(case_dir) if case_dir is not None else []
    # run-specific warnings (a stage over its mem_mb) live in the provenance record, not the results
    warnings += [normalize(w, w.get("stage")) for w in (provenance or {}).get("warnings") or ()]
    accept = ((provenance or {}).get("config") or {}).get("accept_warnings") or ()
    seg = read_json(artefacts.get("segmentation")) if artefacts.get("segmentation") else None
    return warnings, list(accept), segmentation_quality(seg)


def write_case_report(case_id: str, artefacts: Mapping[str, str | os.PathLike], out_dir: str | os.PathLike,
                      provenance: Mapping | None = None) -> Path:
    """Figures, tables and index.html of one case under ``out_dir`` (``results/{case}/report``).

    Built in a temporary sibling folder, then ``figures/``, ``tables/`` and ``index.html`` replace
    the old ones. Returns the path of index.html.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".part", dir=out_dir.parent))
    try:
        problems: list[str] = []
        figures = case_figures(artefacts, tmp, problems)
        tables = case_tables(artefacts, provenance, problems)
        (tmp / "figures").mkdir(exist_ok=True)
        (tmp / "tables").mkdir(exist_ok=True)
        for name, table in tables.items():
            _write_text(tmp / "tables" / f"{name}.html",
                        _page(f"{case_id}: {table['title']}", f"<h2>{html.escape(table['title'])}</h2>"
                                                               + table_html(table)))
        box = check_box_html(*case_checks(artefacts, provenance), files=print_files(artefacts))
        _write_text(tmp / "index.html", case_index_html(case_id, figures, tables, tmp, problems, artefacts,
                                                        check_box=box))
        out_dir.mkdir(parents=True, exist_ok=True)
        for item in ("figures", "tables", "index.html"):
            target = out_dir / item
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
            os.replace(tmp / item, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("case report of %s: %d figures, %d tables -> %s", case_id, len(figures), len(tables), out_dir)
    return out_dir / "index.html"


# --------------------------------------------------------------------------- study: errors of a case

_LOG_RECORD = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d[,.]\d+ (?P<level>[A-Z]+) ")


def log_errors(log_file: str | os.PathLike, max_lines: int = 12) -> str | None:
    """The last ERROR record of a stage log (the format of
    :func:`mandible_scaffold.workflow.snakemake_glue.stage_logging`, continuation lines such as a traceback
    included, shortened to its last ``max_lines`` lines), else the last lines mentioning ERROR,
    else None."""
    try:
        lines = Path(log_file).read_text(errors="replace").splitlines()
    except OSError:
        return None
    records: list[list[str]] = []
    levels: list[str] = []
    for line in lines:
        m = _LOG_RECORD.match(line)
        if m:
            records.append([line])
            levels.append(m.group("level"))
        elif records:
            records[-1].append(line)
    errors = [r for r, lev in zip(records, levels) if lev in ("ERROR", "CRITICAL")]
    if errors:
        rec = [ln for ln in errors[-1] if ln.strip()]
        rec[0] = rec[0].split(" ", 2)[2]  # drop the time stamp: "ERROR name: message"
        return "\n".join(rec if len(rec) <= max_lines else [rec[0], "…"] + rec[-(max_lines - 1):])
    plain = [ln for ln in lines if "ERROR" in ln or ln.startswith(("Traceback", "Error"))]
    return "\n".join(plain[-max_lines:]) if plain else None


def snakemake_failures(snakemake_log: str | os.PathLike | None) -> dict[str, list[str]]:
    """``{case: [rule, ...]}`` of the jobs Snakemake's own log reports as failed ("Error in rule
    R:" blocks; the case is read from the block's ``log: logs/{case}/...`` or ``wildcards:
    case=...`` line)."""
    out: dict[str, list[str]] = {}
    if isinstance(snakemake_log, (list, tuple)):  # Snakemake passes its log file(s) as a list
        for f in snakemake_log:
            for case, rules in snakemake_failures(f).items():
                out.setdefault(case, []).extend(r for r in rules if r not in out.get(case, []))
        return out
    if not snakemake_log or not Path(snakemake_log).is_file():
        return out
    rule = None
    for line in Path(snakemake_log).read_text(errors="replace").splitlines():
        m = re.match(r"^Error in rule (\S+?):", line.strip())
        if m:
            rule = m.group(1)
            continue
        if rule is None:
            continue
        s = line.strip()
        case = None
        m = re.search(r"wildcards:.*\bcase=([A-Za-z0-9_-]+)", s)
        if m:
            case = m.group(1)
        m = re.match(r"log: .*?\blogs/([A-Za-z0-9_-]+)/", s)
        if case is None and m:
            case = m.group(1)
        if case is not None:
            out.setdefault(case, [])
            if rule not in out[case]:
                out[case].append(rule)
            rule = None
        elif not line.startswith((" ", "\t")) and s:
            rule = None
    return out


def case_error(logs_dir: str | os.PathLike) -> tuple[str, str] | None:
    """``(stage, message)`` of the most recently written stage log of a case that holds an error."""
    logs_dir = Path(logs_dir)
    if not logs_dir.is_dir():
        return None
    found = []
    for f in logs_dir.glob("*.log"):
        msg = log_errors(f)
        if msg:
            found.append((f.stat().st_mtime, f.stem, msg))
    if not found:
        return None
    _, stage, msg = max(found)
    return stage, msg


# --------------------------------------------------------------------------- study: one row per case

#: Leading CSV columns; the others (repair distances, stage times) follow sorted.
SUMMARY_COLUMNS = (
    ["case", "status", "failed_stage", "error", "warnings", "serious_warnings", "accepted_warnings",
     "warning_codes"]
    + [f"volume_{m}_mm3" for m in MESHES]
    + [f"watertight_{m}" for m in MESHES]
    + ["porosity_" + k.split(".", 1)[1] for k in POROSITY_KEYS]
    + ["symmetry_rms_mm", "symmetry_confidence", "segmentation_voxels", "segmentation_volume_mm3",
       "time_total_s", "cpu_time_total_s", "max_rss_mb"]
)


def case_summary(case_dir: str | os.PathLike, logs_dir: str | os.PathLike | None = None,
                 expected: Sequence[str] = ("original.stl",), failed_rules: Sequence[str] = ()) -> dict:
    """Key numbers of one case (a flat dict: one CSV row); reads only what exists.

    ``status``: ``failed`` (an ERROR in a stage log, or a rule Snakemake reports failed),
    ``incomplete`` (no error, but a file of ``expected`` is missing: not run yet, or upstream of
    it failed without a log), ``ok``. Porosities are percent; volumes mm³; times s; memory MB.
    """
    from mandible_scaffold.report.provenance import stage_benchmarks, stage_peak_mb

    case_dir = Path(case_dir)
    cid = case_dir.name
    logs_dir = Path(logs_dir) if logs_dir is not None else case_dir.parent.parent / "logs" / cid
    row: dict = {"case": cid}
    problems: list[str] = []
    for m in MESHES:
        qa = read_json(case_dir / f"{m}.qa.json", problems)
        if qa is not None:
            row[f"volume_{m}_mm3"] = number(qa.get("volume_mm3"))
            row[f"watertight_{m}"] = qa.get("watertight")
    metrics = read_json(case_dir / "metrics.json", problems)
    for key in POROSITY_KEYS:
        val = number(lookup(metrics, key))
        if val is None:
            val = number(lookup(metrics, key.split(".", 1)[1]))
        if val is not None:
            row["porosity_" + key.split(".", 1)[1]] = 100.0 * val
    for key, val in _flatten(metrics or {}).items():
        if (key.startswith("repair.") or "distance" in key or "hausdorff" in key) and number(val) is not None:
            row["repair_" + key.removeprefix("repair.").replace(".", "_")] = number(val)
    plane = plane_info(read_json(case_dir / "plane.json", problems))
    row["symmetry_rms_mm"] = plane.get("rms_mm")
    row["symmetry_confidence"] = plane.get("confidence")
    seg = read_json(case_dir / "segmentation.json", problems)
    if seg is not None:
        row["segmentation_voxels"] = number(seg.get("voxels"))
        row["segmentation_volume_mm3"] = number(seg.get("volume_mm3"))
    bench = stage_benchmarks(sorted(logs_dir.glob("*.benchmark.tsv"))) if logs_dir.is_dir() else None
    _case_warnings_row(case_dir, row, problems, bench)
    if bench and bench["stages"]:
        for stage, b in bench["stages"].items():
            row[f"time_{stage}_s"] = b["s"]
            row[f"max_rss_{stage}_mb"] = stage_peak_mb(b)
        row["time_total_s"] = bench["total"]["s"]
        row["cpu_time_total_s"] = bench["total"]["cpu_time_s"]
        row["max_rss_mb"] = bench["total"]["max_rss_mb"]
    err = case_error(logs_dir)
    missing = [f for f in expected if not (case_dir / f).exists()]
    if err is not None:
        row.update(status="failed", failed_stage=err[0], error=err[1])
    elif failed_rules:
        row.update(status="failed", failed_stage=", ".join(failed_rules),
                   error=f"rule(s) {', '.join(failed_rules)} failed without an error in "
                         f"{logs_dir}/*.log (killed? out of memory or time?); see Snakemake's log")
    elif missing:
        row.update(status="incomplete", error="missing: " + ", ".join(missing))
    else:
        row["status"] = "ok"
    if problems:
        row["error"] = "; ".join(filter(None, [row.get("error"), *problems]))
    return row


def _case_warnings_row(case_dir: Path, row: dict, problems: list[str], bench: Mapping | None = None) -> None:
    """Warning counts and codes of a case into its summary row; the warnings themselves under
    ``_warnings`` (not a CSV column) for the study page. ``bench``: the case's
    :func:`~mandible_scaffold.report.provenance.stage_benchmarks` (all stages, the report's too), whose
    stages over their mem_mb are warnings of this run."""
    from mandible_scaffold.checks import case_warnings, normalize, summary_counts
    from mandible_scaffold.report.provenance import memory_warnings

    found = case_warnings(case_dir) + [normalize(w, w.get("stage")) for w in memory_warnings(bench or {})]
    prov = read_json(case_dir / "provenance.json", problems) or {}
    accept = (prov.get("config") or {}).get("accept_warnings") or ()
    counts = summary_counts(found, accept)
    row.update(warnings=counts["warnings"], serious_warnings=counts["serious"],
               accepted_warnings=counts["accepted"],
               warning_codes=" ".join(sorted({w["code"] for w in found})))
    row["_warnings"] = found
    row["_accept"] = list(accept)


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


# --------------------------------------------------------------------------- study: CSV, plots, page


def study_summary(case_dirs: Iterable[str | os.PathLike], out_csv: str | os.PathLike,
                  out_png_dir: str | os.PathLike, logs_root: str | os.PathLike | None = None,
                  expected: Sequence[str] = ("original.stl",), snakemake_log: str | os.PathLike | None = None,
                  out_html: str | os.PathLike | None = None) -> list[dict]:
    """One row per case (:func:`case_summary`) into ``out_csv``, plots across patients into
    ``out_png_dir`` (``porosity.png``, ``volumes.png``, ``times.png``, ``memory.png``, each when it
    has data) and, with ``out_html``, a page with the table, the errors of failed cases and the plots.

    ``logs_root``: folder holding ``{case}/*.log`` (default: ``logs`` beside ``results``);
    ``snakemake_log``: Snakemake's own log of the run, to catch jobs that died without a message.
    Never needs a case to have succeeded. Returns the rows.
    """
    case_dirs = [Path(c) for c in case_dirs]
    failures = snakemake_failures(snakemake_log)
    rows = []
    for c in case_dirs:
        logs_dir = Path(logs_root) / c.name if logs_root is not None else None
        try:
            rows.append(case_summary(c, logs_dir, expected, failures.get(c.name, ())))
        except Exception as exc:  # noqa: BLE001 - one unreadable case must not stop the others
            log.warning("study summary: case %s unreadable: %s", c.name, exc)
            rows.append({"case": c.name, "status": "failed", "failed_stage": "summary",
                         "error": f"summary could not read the case: {exc}"})
    columns = list(SUMMARY_COLUMNS)
    extra = sorted({k for r in rows for k in r if k not in columns and not k.startswith("_")},
                   key=lambda k: (not k.startswith("repair_"), not k.startswith("time_"), k))
    columns += extra
    _write_csv(Path(out_csv), rows, columns)
    plots = study_plots(rows, out_png_dir)
    if out_html is not None:
        _write_text(Path(out_html), study_html(rows, plots, Path(out_html).parent, Path(out_csv),
                                               case_dirs={c.name: c for c in case_dirs}))
    return rows


def _write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
        os.chmod(tmp, default_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def study_plots(rows: Sequence[dict], out_dir: str | os.PathLike) -> dict[str, Path]:
    """Plots across cases; a plot without any value is not made. Up to 40 cases: bars per case
    (failed cases' names in red); more: one box per quantity with the cases as points."""
    out_dir = Path(out_dir)
    made = {}
    cases = [r["case"] for r in rows]
    failed = [r.get("status") == "failed" for r in rows]
    specs = {
        "porosity": ("porosity (%)", "Porosity by method", {lab: "porosity_" + k.split(".", 1)[1]
                                                             for k, lab in POROSITY_KEYS.items()}, False),
        "volumes": ("volume (cm³)", "Mesh volumes", {m: f"volume_{m}_mm3" for m in MESHES}, False),
        "times": ("time (s)", "Stage run times", {k[5:-2]: k for k in sorted({k for r in rows for k in r
                                                                            if k.startswith("time_")
                                                                            and k != "time_total_s"})}, True),
        "memory": ("peak RSS (MB)", "Peak memory per stage",
                   {k[8:-3]: k for k in sorted({k for r in rows for k in r if k.startswith("max_rss_") and k != "max_rss_mb"})}, False),
    }
    for name, (ylabel, title, series, stacked) in specs.items():
        scale = 1e-3 if name == "volumes" else 1.0
        data = {lab: np.array([number(r.get(col)) if number(r.get(col)) is not None else np.nan
                               for r in rows], float) * scale for lab, col in series.items()}
        data = {lab: v for lab, v in data.items() if np.isfinite(v).any()}
        if not data:
            continue
        path = out_dir / f"{name}.png"
        _bars_across_cases(cases, failed, data, path, ylabel, title, stacked,
                           band=POROSITY_TARGET if name == "porosity" else None)
        made[name] = path
    return made


def _bars_across_cases(cases, failed, data: dict, path: Path, ylabel: str, title: str, stacked: bool, band=None):
    from matplotlib.figure import Figure

    from mandible_scaffold.report.render import _save

    n, k = len(cases), len(data)
    many = n > 40
    width_in = 9.0 if many else min(30.0, max(9.0, 0.25 * n * (1 if stacked else max(k, 2)) + 4.0))
    fig = Figure(figsize=(width_in, 4.8), dpi=100, facecolor="white")
    right = 1.0 - 2.3 / width_in  # room for the legend
    ax = fig.add_axes([0.7 / width_in, 0.25, right - 0.8 / width_in, 0.65])
    if band is not None:
        ax.axhspan(*band, color="#4caf50", alpha=0.12, label=f"target {band[0]:g}..{band[1]:g}", zorder=0)
    if many:
        vals = [v[np.isfinite(v)] for v in data.values()]
        ax.boxplot(vals, tick_labels=list(data), zorder=2)
        rng = np.random.default_rng(0)
        for i, v in enumerate(vals):
            ax.plot(i + 1 + rng.uniform(-0.15, 0.15, v.size), v, ".", color="C0", alpha=0.5, zorder=3)
        ax.set_xlabel(f"{n} cases")
    else:
        x = np.arange(n)
        bottom = np.zeros(n)
        w = 0.8 if stacked else 0.8 / k
        for i, (lab, v) in enumerate(data.items()):
            vv = np.nan_to_num(v)
            if stacked:
                ax.bar(x, vv, w, bottom=bottom, label=lab, color=f"C{i % 10}", edgecolor="k", linewidth=0.4, zorder=2)
                bottom += vv
            else:
                ax.bar(x - 0.4 + w * (i + 0.5), vv, w, label=lab, color=f"C{i % 10}", edgecolor="k",
                       linewidth=0.4, zorder=2)
        ax.set_xticks(x, cases, rotation=35 if n > 3 else 0, ha="right" if n > 3 else "center", fontsize=8)
        for tick, bad in zip(ax.get_xticklabels(), failed):
            if bad:
                tick.set_color("#c62828")
                tick.set_fontweight("bold")
        ax.set_xlim(-0.6, n - 0.4)
        if any(failed):
            ax.text(0.0, -0.3, "red: failed case (values up to the failed stage)", transform=ax.transAxes,
                    fontsize=7, color="#c62828", va="top")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.grid(True, axis="y", linewidth=0.3, alpha=0.6, zorder=0)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    _save(fig, path, 100)


_STUDY_TABLE = [("case", "case"), ("status", "status"), ("failed stage", "failed_stage"),
                ("original (cm³)", "volume_original_mm3"), ("repair (cm³)", "volume_repair_mm3"),
                ("prosthesis (cm³)", "volume_prosthesis_mm3"), ("scaffold (cm³)", "volume_scaffold_mm3"),
                ("practical porosity (%)", "porosity_practical"), ("exact porosity (%)", "porosity_theoretical_exact"),
                ("physical porosity (%)", "porosity_physical"), ("symmetry RMS (mm)", "symmetry_rms_mm"),
                ("warnings (serious)", "warnings"), ("time (s)", "time_total_s"), ("peak RSS (MB)", "max_rss_mb")]


def study_html(rows: Sequence[dict], plots: Mapping[str, Path], out_dir: Path, csv_path: Path | None = None,
               case_dirs: Mapping[str, Path] | None = None) -> str:
    """The study page: status table (links to each case report), errors of failed cases, plots.
    ``case_dirs``: case id -> results folder (default: beside ``out_dir``)."""
    counts = {s: sum(r.get("status") == s for r in rows) for s in ("ok", "incomplete", "failed")}
    parts = [f"<h1>Study summary: {len(rows)} cases</h1>",
             f"<p>{counts['ok']} ok, {counts['incomplete']} incomplete, {counts['failed']} failed. "
             f"Written {time.strftime('%Y-%m-%d %H:%M:%S')}."
             + (f" Data: <a href=\"{html.escape(os.path.relpath(csv_path, out_dir))}\">"
                f"{html.escape(csv_path.name)}</a>." if csv_path is not None else "") + "</p>",
             "<p class=\"note\">Snakemake's report of the finished cases: "
             f"<code>{html.escape(report_command(out_dir))}</code></p>"]
    table_rows, classes = [], []
    for r in rows:
        cells = []
        for _, key in _STUDY_TABLE:
            val = r.get(key)
            if key.startswith("volume_"):
                val = number(val) / 1e3 if number(val) is not None else None
            if key == "warnings":
                n = r.get("warnings")
                cells.append("–" if n is None else html.escape(f"{n} ({r.get('serious_warnings', 0)})"))
                continue
            if key == "case":
                idx = Path((case_dirs or {}).get(r["case"], out_dir.parent / r["case"])) / "report" / "index.html"
                rel = Path(os.path.relpath(idx, out_dir)).as_posix()
                cells.append(f"<a href=\"{html.escape(rel)}\">{html.escape(r['case'])}</a>" if idx.is_file()
                             else html.escape(r["case"]))
            else:
                cells.append(html.escape(_fmt(number(val), 2) if number(val) is not None else _fmt(val)))
        table_rows.append(cells)
        classes.append(r.get("status") if r.get("status") in ("failed", "incomplete") else "")
    parts.append("<h2>Cases</h2>" + table_html({"columns": [c for c, _ in _STUDY_TABLE], "rows": table_rows},
                                               classes, raw_columns=range(len(_STUDY_TABLE))))
    bad = [r for r in rows if r.get("status") in ("failed", "incomplete")]
    if bad:
        parts.append("<h2>Failed and incomplete cases</h2><table><thead><tr><th>case</th><th>status</th>"
                     "<th>stage</th><th>last error</th></tr></thead><tbody>"
                     + "".join(f"<tr class=\"{html.escape(r['status'])}\"><td>{html.escape(r['case'])}</td>"
                               f"<td>{html.escape(r['status'])}</td><td>{html.escape(str(r.get('failed_stage') or '–'))}"
                               f"</td><td><pre>{html.escape(str(r.get('error') or ''))}</pre></td></tr>"
                               for r in bad) + "</tbody></table>")
    warned = [r for r in rows if r.get("_warnings")]
    if warned:
        from mandible_scaffold.checks import severity

        body, classes = [], []
        for r in warned:
            for w in r["_warnings"]:
                st = severity(w, r.get("_accept", ()))
                body.append([r["case"], w.get("stage", "?"), st, w["code"], w["message"]])
                classes.append(st if st in ("serious", "accepted") else "")
        parts.append("<h2 id=\"warnings\">Warnings (check before printing)</h2>"
                     + table_html({"columns": ["case", "stage", "severity", "code", "message"], "rows": body,
                                   "note": "Every warning written by the stages of each case; serious ones stop "
                                           "a stage unless the case accepts them."}, classes))
    for name, path in plots.items():
        rel = Path(os.path.relpath(path, out_dir)).as_posix()
        parts.append(f"<h2>{html.escape(name.capitalize())}</h2><figure><img src=\"{html.escape(rel)}\" "
                     f"alt=\"{html.escape(name)}\"></figure>")
    return _page("Study summary", "\n".join(parts))


def write_study_summary(case_ids: Sequence[str], results: str | os.PathLike = "results",
                        logs: str | os.PathLike = "logs", out_dir: str | os.PathLike | None = None,
                        expected: Sequence[str] = ("original.stl",), snakemake_log=None,
                        raise_errors: bool = False) -> Path | None:
    """The study summary of the cases ``case_ids`` into ``results/_study/`` (``summary.csv``,
    ``index.html``, plots): what the Snakefile's ``onsuccess``/``onerror`` handlers call.

    By default a failure here is logged and swallowed (it must not hide the run's own result);
    returns the HTML path, or None when it failed.
    """
    out_dir = Path(out_dir) if out_dir is not None else Path(results) / STUDY_DIR
    run_cases = list(case_ids)
    case_ids = run_cases + [c for c in result_cases(results, logs) if c not in run_cases]
    try:
        if STUDY_DIR in case_ids and out_dir == Path(results) / STUDY_DIR:
            raise ConfigError(f"a case is named '{STUDY_DIR}', the folder of the study summary; rename the case")
        rows = study_summary([Path(results) / c for c in case_ids], out_dir / "summary.csv", out_dir,
                             logs_root=logs, expected=expected, snakemake_log=snakemake_log,
                             out_html=out_dir / "index.html")
    except Exception as exc:  # noqa: BLE001
        if raise_errors:
            raise
        log.error("study summary not written: %s", exc)
        return None
    done = write_report_config(case_ids, results, out_dir)
    by_case = {r["case"]: r for r in rows}
    for c in run_cases:   # the cases of this run, each with where to look
        print(case_outcome(Path(results) / c, by_case.get(c)))
    warned = [r for r in rows if r.get("warnings")]
    if warned:
        n = sum(int(r["warnings"]) for r in warned)
        which = ", ".join("{}: {}".format(r["case"], r["warnings"]) for r in warned[:8])
        print(f"study summary: {n} warning(s) in {len(warned)} case(s) ({which}"
              f"{', ...' if len(warned) > 8 else ''}); read them before printing: "
              f"{out_dir / 'index.html'}#warnings and each case's report")
    if done:
        print(f"study summary of {len(case_ids)} case(s): {out_dir / 'index.html'}; Snakemake report of the "
              f"{len(done)} case(s) with a report, from every run so far:\n  {report_command(out_dir)}")
    else:
        print(f"study summary of {len(case_ids)} case(s): {out_dir / 'index.html'} (no case has a report yet: "
              f"the run ended before report_case, at a target such as repair.stl or at an error)")
    return out_dir / "index.html"


def report_command(out_dir: str | os.PathLike = Path("results") / STUDY_DIR) -> str:
    """The ``snakemake --report`` command of every finished case (:func:`write_report_config`)."""
    out_dir = Path(out_dir)
    return (f"snakemake --configfile {out_dir / 'report_config.yaml'} --report report.zip "
            f"$(cat {out_dir / 'report_targets.txt'})")


def write_report_config(case_ids: Sequence[str], results: str | os.PathLike, out_dir: str | os.PathLike) -> list[str]:
    """``report_targets.txt`` (each finished case's ``report/index.html``) and ``report_config.yaml``
    (a study of those cases, each with the settings its report was made with, read from its
    ``provenance.json``) in ``out_dir``; returns the targets.

    ``snakemake --report`` builds the workflow's graph for its targets from the config it is given,
    and refuses a target of a case that config does not hold (or a missing output): cases of earlier
    runs, with other config files, are in the summary but in no one config file. The recorded
    settings are the ones each case ran with, so the graph is the one that made its results.
    """
    import yaml

    out_dir = Path(out_dir)
    done, configs = [], []
    for c in case_ids:
        index = Path(results) / c / "report" / "index.html"
        config = (read_json(Path(results) / c / "provenance.json") or {}).get("config")
        if index.is_file() and isinstance(config, dict) and (config.get("case") or {}).get("id") == c:
            done.append(str(index))
            configs.append(config)
        elif index.is_file():
            log.warning("case %s: its provenance.json records no settings; it is left out of the Snakemake "
                        "report (run its report_case again)", c)
    _write_text(out_dir / "report_targets.txt", "".join(f"{t}\n" for t in done))
    text = ("# The finished cases with the settings each ran with (from results/<case>/provenance.json),\n"
            f"# for: {report_command(out_dir)}\n" + yaml.safe_dump({"cases": configs}, sort_keys=False)) \
        if configs else "# no finished case yet\n"
    _write_text(out_dir / "report_config.yaml", text)
    return done


def result_cases(results: str | os.PathLike = "results", logs: str | os.PathLike = "logs") -> list[str]:
    """Ids of every case with results (or logs) on disk: the study summary keeps cases of earlier
    runs, each as its last run left it."""
    from mandible_scaffold.checks import STAGE_JSON

    known = set(ARTEFACTS.values()) | {f for files in STAGE_JSON.values() for f in files}
    found = set()
    for root, markers in ((Path(results), known), (Path(logs), None)):
        if not root.is_dir():
            continue
        for d in root.iterdir():
            if not d.is_dir() or d.name.startswith((".", "_")) or not re.fullmatch(r"[A-Za-z0-9_-]+", d.name):
                continue
            if markers is None or any((d / m).exists() for m in markers) or (d / "phantom").is_dir():
                found.add(d.name)
    return sorted(found)
