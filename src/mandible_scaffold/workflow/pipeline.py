"""Stage entry points on files: read the stage's inputs, call the library, write outputs.

Each function is what one Snakemake rule runs (through a short script in ``scripts/``),
and can be called directly from Python for the same result. Outputs are written
atomically, so a failed stage leaves nothing half-written.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from mandible_scaffold.config import InputSettings, PhantomSettings, SegmentationSettings, SurfaceSettings
from mandible_scaffold.errors import InputError, QAError
from mandible_scaffold.ct.volume import load_nrrd, save_volume

log = logging.getLogger(__name__)


def run_phantom(settings: PhantomSettings, out_dir: str | Path) -> dict:
    """Write the synthetic head CT of a phantom case (DICOM series + ground truth)."""
    from mandible_scaffold.ct.phantom import write_phantom

    truth = write_phantom(settings, out_dir)
    log.info("phantom written to %s", out_dir)
    return truth


def run_import_ct(inp: InputSettings, out_volume: str | Path, out_meta: str | Path,
                  phantom_dir: str | Path | None = None) -> None:
    """Read the case's CT into an HU volume in LPS (``ct.nrrd``) with its reading report."""
    from mandible_scaffold.ct.readers import read_dicom_series, read_input
    from mandible_scaffold.meshqa import write_json
    from mandible_scaffold.segmentation.plausibility import ct_gate

    if inp.kind == "phantom":
        if phantom_dir is None:
            raise InputError("input.kind 'phantom' needs the phantom folder written by the phantom stage")
        volume = read_dicom_series(Path(phantom_dir) / "ct")
    elif inp.kind == "mask":
        raise InputError("input.kind 'mask' has no CT to import; the mask goes straight to segmentation")
    else:
        volume = read_input(inp)
    # the entry gate: grid, NaN voxels, HU of air and bone (refuses; a few NaN filled and warned)
    volume, gate = ct_gate(volume)
    volume.meta["warnings"] = list(volume.meta.get("warnings", [])) + gate["warnings"]
    for w in volume.meta.get("warnings", []):
        log.warning("%s", w["message"] if isinstance(w, dict) else w)
    # HU are integers by definition; int16 halves the cache against float32.
    hu = np.clip(np.round(volume.data), -32768, 32767).astype(np.int16)
    save_volume(out_volume, volume.with_data(hu))
    write_json(_volume_report(volume), out_meta)


def run_segment(inp: InputSettings | dict, settings: SegmentationSettings, out_mask: str | Path,
                out_report: str | Path, ct_path: str | Path | None = None, defect=None) -> None:
    """Mandible mask from the imported CT, or from a ready mask file (``input.kind: mask``).

    ``defect``: the case's defect section (dict), kept out of the quality checks that a defect
    would fail (continuity of the inferior border, a resected condyle)."""
    from mandible_scaffold.ct.readers import read_mask
    from mandible_scaffold.meshqa import write_json
    from mandible_scaffold.segmentation.isolation import isolate_mandible, ready_mask_quality
    from mandible_scaffold.segmentation.plausibility import mask_gate, ready_mask_verdict
    from mandible_scaffold.segmentation.quality import defect_exclusion

    if getattr(inp, "kind", None) == "mask":
        mask = read_mask(inp)
        mask_gate(mask, str(inp.path), defect)
        report = {"method": "ready mask", "source": str(inp.path), "label": inp.label}
        report.update(ready_mask_quality(mask, defect_exclusion(mask, defect), settings))
        # a ready mask that fails its account stops the stage as a failed segmentation does
        report["warnings"] = list(report.get("warnings", [])) + ready_mask_verdict(report["quality"], str(inp.path))
    else:
        if ct_path is None:
            raise InputError("segmentation of a CT needs the imported volume (ct.nrrd)")
        hu = load_nrrd(ct_path)
        mask, report = isolate_mandible(hu, settings, exclude=defect_exclusion(hu, defect))
    voxels = int(np.count_nonzero(mask.data))
    report.update(voxels=voxels, volume_mm3=voxels * mask.voxel_volume,
                  spacing_mm=mask.spacing.tolist())
    log.info("mandible mask: %d voxels, %.0f mm^3", voxels, report["volume_mm3"])
    save_volume(out_mask, mask.with_data(mask.data.astype(np.uint8)))
    write_json(report, out_report)


def run_reconstruct(settings: SurfaceSettings, mask_path: str | Path, out_mesh: str | Path,
                    out_qa: str | Path, max_shells: int = 1) -> None:
    """Marching cubes of the mandible mask → ``original.stl`` (LPS mm) and its QA.

    ``max_shells`` is 2 when a segmental defect has split the mandible into two stumps."""
    from mandible_scaffold.meshqa import require_qa, snap_to_stl_precision, write_json, write_mesh
    from mandible_scaffold.segmentation.surface import mask_to_mesh

    mask = load_nrrd(mask_path)
    mask = mask.with_data(mask.data > 0)
    mesh = mask_to_mesh(mask, settings)
    bridged = mesh.metadata.get("face_bridged_voxels", 0)
    mesh = snap_to_stl_precision(mesh)
    try:
        qa = require_qa(mesh, stage="reconstruct (original.stl)", max_shells=max_shells)
    except QAError as exc:
        if max_shells == 1 and "shells, at most 1 allowed" in str(exc):
            raise QAError(f"{exc}. A mandible in two pieces is what a CT taken after a resection shows: add a "
                          f"`defect` section to the case (the two resection planes, or a box) so the two stumps "
                          f"are expected and repaired; otherwise check the segmentation (a loose fragment "
                          f"above segmentation.min_island_mm3).") from None
        raise
    qa["mask_volume_mm3"] = float(np.count_nonzero(mask.data) * mask.voxel_volume)
    qa["volume_vs_mask"] = qa["volume_mm3"] / qa["mask_volume_mm3"] - 1.0
    qa["face_bridged_voxels"] = int(bridged)
    write_mesh(mesh, out_mesh)
    write_json(qa, out_qa)


def run_import_mesh(inp, out_mesh: str | Path, out_qa: str | Path, max_shells: int = 1, defect=None) -> None:
    """A surface mesh file (``input.kind: mesh``) → ``original.stl`` (LPS mm, cuts capped) and its QA.

    ``max_shells`` is 2 when a segmental defect leaves two stumps; the import report (capped cuts,
    dropped fragments, warnings) is ``original.qa.json`` → ``mesh_import``. The reader refuses a
    truncated or non-finite file and a size no mandible has as it reads it; the entry gate warns
    (serious) of a mesh that is no arch after the import; ``defect``: the case's defect section (a box holding the
    whole mesh is refused)."""
    from mandible_scaffold.repair.meshinput import import_mesh
    from mandible_scaffold.meshqa import require_qa, snap_to_stl_precision, write_json, write_mesh
    from mandible_scaffold.segmentation.plausibility import box_fraction, check_defect_region, mesh_gate

    # the reader gates the file (truncation, non-finite vertices, size) as it reads it
    mesh, report = import_mesh(inp.path, inp, max_pieces=max_shells)
    mesh = snap_to_stl_precision(mesh)
    check_defect_region(defect, box_fraction(mesh.vertices, defect), "mesh")
    qa = require_qa(mesh, stage="import_mesh (original.stl)", max_shells=max_shells)
    report["warnings"] = list(report["warnings"]) + mesh_gate(mesh)[0]
    for w in report["warnings"]:
        log.warning("%s", w["message"])
    write_mesh(mesh, out_mesh)
    write_json({**qa, "mesh_import": {k: v for k, v in report.items() if k != "warnings"},
                "warnings": report["warnings"]}, out_qa)


def _volume_report(volume) -> dict:
    meta = {k: v for k, v in volume.meta.items() if k != "warnings"}
    return {
        "shape": list(volume.shape),
        "spacing_mm": volume.spacing.tolist(),
        "origin_mm": volume.origin.tolist(),
        "direction": volume.direction.tolist(),
        "frame": "LPS",
        "value_range": [float(volume.data.min()), float(volume.data.max())],
        "warnings": list(volume.meta.get("warnings", [])),
        "meta": meta,
    }


def _load_mesh(path: str | Path, stage: str):
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=True)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: no triangle mesh in the file ({stage} input)")
    return mesh


def run_repair(defect, repair, original_path: str | Path, out_repair: str | Path, out_mirror: str | Path,
               out_plane: str | Path, out_qa: str | Path, ct_path: str | Path | None = None) -> None:
    """Repair model (paper §3.2): mirror substitution or hole filling → ``repair.stl``.

    ``plane.json`` holds the mid-sagittal plane (LPS), its asymmetry and confidence, the defect
    position (1 left, 2 right, 3 across the midline) and the method chosen; for ``defect.arch`` also
    the cuts placed on the arch (``arch``, ``resection_planes``), which the prosthesis stage reads.
    ``ct_path``: the case's CT (``ct.nrrd``; none for a mask or mesh input): for one stump its skull's
    fossae correct the plane (``repair.skull``), and ``plane.json`` → ``skull`` reports them and the
    rebuilt condyle's distance from where the fossa puts it.
    """
    from mandible_scaffold.meshqa import require_qa, snap_to_stl_precision, write_json, write_mesh
    from mandible_scaffold.repair.arch import resolve_arch_defect
    from mandible_scaffold.repair.model import repair_model

    original = _load_mesh(original_path, "repair")
    defect, arch = resolve_arch_defect(defect, original, repair)   # defect.arch: cuts on this mandible's arch
    skull = load_nrrd(ct_path) if ct_path is not None and repair.skull.use else None
    repaired, mirror, report = repair_model(original, defect, repair, skull=skull)
    repaired, mirror = snap_to_stl_precision(repaired), snap_to_stl_precision(mirror)
    qa = require_qa(repaired, stage="repair (repair.stl)")
    plane = dict(report["plane"])
    plane.pop("candidates", None)
    # "method" is the repair's (mirror or hole filling); how the plane itself was had (fitted, or given
    # as a point and normal or as landmarks) is kept beside it
    plane["plane_method"] = plane.get("method")
    plane.update(frame="LPS", position=report["position"], side=report["side"], method=report["method"])
    plane["branch"] = report.get("branch")   # why mirror or hole filling, and by what margin (mm)
    plane["stump_misfit_mm"] = report.get("stump_misfit_mm")   # the placed mirror's misfit at the stumps
    if report.get("hole_fill_method"):      # #27: what bridged a gap across the midline, and from what
        sm = report.get("shape_model") or {}
        plane["hole_fill"] = {"method": report["hole_fill_method"], "shape_model_fit": sm.get("fit"),
                              "atlas_shapes": sm.get("atlas_shapes"), "atlas_skipped": len(sm.get("atlas_skipped") or []),
                              "fell_back_to_loft": sm.get("failed")}
    _add_posture(plane, defect, original, repaired)
    _add_fossa_check(plane, repaired)
    if arch is not None:
        plane.update(arch)
    log.info("defect position %s (%s), method %s; plane normal %s, RMS asymmetry %.2f mm",
             report["position"], report["side"], report["method"], np.round(plane["normal"], 4).tolist(),
             plane.get("rms_mm", float("nan")))
    write_mesh(mirror, out_mirror)
    write_mesh(repaired, out_repair)
    write_json(plane, out_plane)
    write_json({**qa, "report": report}, out_qa)


def run_plan(case_id: str, repair, original_path: str | Path, out_record: str | Path, out_figure: str | Path,
             defect=None) -> None:
    """The planning sheet (:mod:`mandible_scaffold.report.plan`): the arch of ``original.stl`` about
    the mid-sagittal plane (``repair.plane`` when given, else fitted), its ticks and landmarks, and
    the cuts of ``defect.arch`` when the case has one."""
    from mandible_scaffold.meshqa import write_json
    from mandible_scaffold.repair.arch import arch_centreline, landmarks, mid_sagittal_for_arch
    from mandible_scaffold.report.plan import plan_figure, plan_record

    original = _load_mesh(original_path, "plan")
    line = arch_centreline(original, mid_sagittal_for_arch(original, repair))
    record = {"case": case_id, **plan_record(original, line, landmarks(original, line), defect)}
    plan_figure(original, line, record, out_figure, title=f"{case_id}: arch, arc length from the symphysis (mm)")
    write_json(record, out_record)
    log.info("plan of %s: arch reaches %.0f mm on each side; %s", case_id, line.extent_mm, out_figure)


def _add_posture(plane: dict, defect, original, repaired) -> None:
    """plane.json's ``posture`` (#28: the plane's roll and turn against the scanner's axes and, for one
    stump, the rebuilt condyle against the native one), its warning beside the plane's own."""
    from mandible_scaffold.repair.posture import posture

    one_stump = defect.box is None and len(defect.planes) == 1
    post = posture(plane, original, repaired, side=plane.get("side"), one_stump=one_stump)
    plane["warnings"] = list(plane.get("warnings") or []) + post.pop("warnings")
    plane["posture"] = post


def _add_fossa_check(plane: dict, repaired) -> None:
    """plane.json's ``skull.fossa_check`` (#28: the rebuilt condyle against where the CT's fossa puts
    it), its warning beside the plane's own; nothing when the skull was not used."""
    from mandible_scaffold.repair.skull import fossa_check

    check = fossa_check(plane, repaired, plane.get("side"))
    if check is None:
        return
    plane["warnings"] = list(plane.get("warnings") or []) + check.pop("warnings")
    plane["skull"] = {**plane["skull"], "fossa_check": check}
    if check.get("distance_mm") is not None:
        log.info("rebuilt condyle %.1f mm from where the CT's fossa puts it", check["distance_mm"])


def run_prosthesis(defect, settings, repair_path: str | Path, plane_path: str | Path,
                   out_prosthesis: str | Path, out_qa: str | Path, ct_path: str | Path | None = None,
                   original_path: str | Path | None = None) -> None:
    """Prosthesis (paper §3.3): the repair model inside the resection border, solid, no teeth.

    With ``original_path`` (the mandible before the repair, whose stumps the part meets) the
    report gets ``cut_faces`` (:mod:`mandible_scaffold.scaffold.cut_faces`): each resection face
    against the stump's section there, a serious warning where they do not meet."""
    from mandible_scaffold.repair.defect import defect_region
    from mandible_scaffold.meshqa import require_qa, snap_to_stl_precision, write_json, write_mesh
    from mandible_scaffold.repair.arch import defect_from_plane_json
    from mandible_scaffold.scaffold.prosthesis import make_prosthesis

    repaired = _load_mesh(repair_path, "prosthesis")
    plane = json.loads(Path(plane_path).read_text())
    defect = defect_from_plane_json(defect, plane)   # defect.arch: the planes the repair placed
    region = defect_region(repaired, defect, plane)
    ct = load_nrrd(ct_path) if ct_path else None
    mesh, report = make_prosthesis(repaired, region, settings, ct=ct, plane=plane)
    mesh = snap_to_stl_precision(mesh)
    report.pop("qa")
    qa = require_qa(mesh, stage="prosthesis (prosthesis.stl)", max_shells=settings.max_shells)
    if original_path:
        from mandible_scaffold.scaffold.cut_faces import check_cut_faces

        cuts = check_cut_faces(mesh, _load_mesh(original_path, "prosthesis"), region, settings.margin_mm,
                               max_point_distance_mm=defect.max_point_distance_mm)
        report["warnings"] = list(report.get("warnings") or []) + cuts.pop("warnings")
        report["cut_faces"] = cuts
    write_mesh(mesh, out_prosthesis)
    write_json({**qa, "report": report}, out_qa)


def run_scaffold(settings, prosthesis_path: str | Path, out_negative: str | Path, out_scaffold: str | Path,
                 out_qa: str | Path, mem_mb: float | None = None, out_arrays: str | Path | None = None) -> dict:
    """Scaffold (paper §4.1): prosthesis − Cartesian lattice negative → ``scaffold.stl``.

    The negative is written as its cells (``negative.npz``, :class:`~mandible_scaffold.scaffold.lattice.NegativeCells`)
    and, with ``lattice.negative`` 'mesh' (or 'auto' on coarse lattices), also as ``negative.stl`` beside it.
    QA runs on the arrays of the mesh as the STL holds it; the STL is written once, and its SHA-256 goes
    into ``scaffold.qa.json`` (the export stage checks it instead of re-checking the mesh). ``mem_mb``:
    the rule's memory (resources.mem_mb), the limit of the memory estimate unless
    ``lattice.max_memory_gb`` is set. ``out_arrays``: the scaffold's indexed mesh beside the STL
    (:func:`~mandible_scaffold.meshqa.write_mesh_arrays`), which export and report read instead of
    welding the STL's corners again.
    """
    import os

    from mandible_scaffold.scaffold.lattice import make_scaffold
    from mandible_scaffold.meshqa import (read_stl_solid, require_qa, snap_to_stl_precision, stl_read_order,
                                          write_json, write_mesh, write_mesh_arrays)

    prosthesis = read_stl_solid(prosthesis_path, "scaffold")
    limit, source = None, "resources.mem_mb of the scaffold rule"
    if settings.max_memory_gb is None and mem_mb:
        limit = float(mem_mb) / 1000.0
    scaffold, cells, report = make_scaffold(prosthesis, settings, with_negative="cells", check_result=False,
                                            memory_limit_gb=limit, memory_limit_source=source)
    mem = report["memory_estimate"]
    log.info("lattice: %d cells, %d scaffold triangles; peak memory estimated %d MB (limit %s)",
             len(cells.cells), len(scaffold.faces), mem["peak_mb"],
             f"{settings.max_memory_gb:g} GB, lattice.max_memory_gb" if settings.max_memory_gb is not None
             else (f"{limit:g} GB, {source}" if limit else "none"))
    scaffold = stl_read_order(snap_to_stl_precision(scaffold))
    normals = np.empty((len(scaffold.faces), 3), np.float32)    # the STL's, from the QA's corner gathers
    qa = require_qa(scaffold, stage="scaffold (scaffold.stl)", face_normals_out=normals)
    neg_tri = report["estimate"]["negative_triangles"]
    want_mesh = settings.negative == "mesh" or (settings.negative == "auto"
                                                and neg_tri <= settings.negative_mesh_max_triangles)
    negative_stl = Path(out_negative).with_suffix(".stl")
    negative = {"file": Path(out_negative).name, "cells": int(len(cells.cells)), "volume_mm3": cells.volume_mm3,
                "triangles_as_mesh": None, "stl": None}
    cells.save(out_negative)
    if want_mesh:
        mesh = snap_to_stl_precision(cells.mesh())
        negative.update(triangles_as_mesh=int(len(mesh.faces)), stl=negative_stl.name,
                        stl_sha256=write_mesh(mesh, negative_stl))
        del mesh
        from mandible_scaffold.outputs import honour_umask

        honour_umask([negative_stl])    # beside the rule's outputs, so the workflow's pass misses it
    elif negative_stl.exists():     # a stale mesh of an earlier, coarser lattice
        os.unlink(negative_stl)
    sha = write_mesh(scaffold, out_scaffold, face_normals=normals)
    del normals
    qa["stl"] = {"sha256": sha, "bytes": 84 + 50 * qa["n_faces"]}
    if out_arrays is not None:
        write_mesh_arrays(scaffold, out_arrays, sha)
        qa["stl"]["arrays"] = Path(out_arrays).name
    write_json({**qa, "negative": negative, "report": report}, out_qa)
    return qa


def run_export(case_id: str, scaffold_path: str | Path, prosthesis_path: str | Path, out_dir: str | Path,
               out_3mf: str | Path, scaffold_qa_path: str | Path | None = None,
               scaffold_arrays_path: str | Path | None = None) -> dict:
    """SLS print files (paper §4.3): binary STL of scaffold and prosthesis named by case, one 3MF (mm).

    Each STL is read once. The scaffold, checked by its own stage, is verified by the SHA-256 and
    counts its ``scaffold.qa.json`` recorded instead of being checked again; the prosthesis (small)
    is checked in full. The print STLs are the stage files with the case header. With
    ``scaffold_arrays_path`` (the stage's indexed copy, which must carry the same SHA-256) the
    scaffold's 3MF mesh is read from it instead of welding the STL.
    """
    from mandible_scaffold.scaffold.export import export_stl_parts, read_part

    qa = json.loads(Path(scaffold_qa_path).read_text()) if scaffold_qa_path else {}
    sha = (qa.get("stl") or {}).get("sha256")
    parts = {"scaffold": read_part(scaffold_path, "scaffold", sha256=sha,
                                   expect={k: qa[k] for k in ("n_vertices", "n_faces") if k in qa} if sha else None,
                                   arrays=scaffold_arrays_path if sha else None),
             "prosthesis": read_part(prosthesis_path, "prosthesis")}
    return export_stl_parts(case_id, parts, out_dir, three_mf_path=out_3mf)


def _add_properties(metrics: dict, lattice, fabrication, scaffold_stl, prosthesis_stl,
                    scaffold_qa: dict | None = None, prosthesis_qa: dict | None = None) -> None:
    """metrics.json ``properties`` (pores, struts, interconnectivity, stiffness, permeability, ...,
    :mod:`mandible_scaffold.scaffold.properties`) and their out-of-band warnings. The QA dicts (of these
    same STLs: each stage checks the mesh its STL holds) give area and volumes."""
    import time

    from mandible_scaffold.config import parse_fabrication, parse_lattice
    from mandible_scaffold.scaffold.properties import lattice_geometry, load_triangles, scaffold_properties

    s, fab = parse_lattice(lattice), parse_fabrication(fabrication or {})
    # the lattice's own cell and thinnest feature (a TPMS: measured on its solved unit cell), never a
    # cylinder lattice's radius and spacing for a case that has none
    geometry = lattice_geometry(s)
    t0 = time.perf_counter()
    measured = None
    if scaffold_qa and prosthesis_qa and all(q.get(k) is not None for q, k in (
            (scaffold_qa, "area_mm2"), (scaffold_qa, "volume_mm3"), (prosthesis_qa, "volume_mm3"))):
        measured = {"scaffold_area_mm2": scaffold_qa["area_mm2"], "scaffold_volume_mm3": scaffold_qa["volume_mm3"],
                    "prosthesis_volume_mm3": prosthesis_qa["volume_mm3"]}
    res = scaffold_properties(load_triangles(scaffold_stl), load_triangles(prosthesis_stl), geometry,
                              beam_diameter_mm=float(fab.beam_diameter_mm),
                              solid_modulus_gpa=getattr(fab, "solid_modulus_gpa", None), measured=measured)
    # the time goes to the log, not metrics.json: its figures must repeat exactly run to run
    log.info("scaffold properties in %.1f s (voxel %.4g mm, regions %s)", time.perf_counter() - t0,
             res["properties"]["voxel_size"]["value"], [g["name"] for g in res["properties"]["regions"]])
    metrics["properties"] = res["properties"]
    metrics.setdefault("warnings", []).extend(res["warnings"])


def run_metrics(case_id: str, lattice, fabrication, paths: dict, out_metrics: str | Path) -> dict:
    """``metrics.json``: porosities (paper, exact, polygonal, mesh, print), pores, SLS checks,
    and the key figures of every earlier stage, read from their QA and report files."""
    from mandible_scaffold.scaffold.analysis import float32_volume_slack_mm3, scaffold_metrics
    from mandible_scaffold.meshqa import write_json

    def read(name):
        return json.loads(Path(paths[name]).read_text()) if name in paths else None

    prosthesis_qa, scaffold_qa = read("prosthesis_qa"), read("scaffold_qa")
    metrics = {"case": case_id, "frame": "LPS", "units": {"length": "mm", "volume": "mm^3", "porosity": "fraction"}}
    metrics.update(scaffold_metrics(lattice, fabrication, prosthesis_qa["volume_mm3"],
                                    scaffold_qa["volume_mm3"], scaffold_qa.get("report"),
                                    (float32_volume_slack_mm3(prosthesis_qa), float32_volume_slack_mm3(scaffold_qa))))
    volumes = {"prosthesis": prosthesis_qa["volume_mm3"], "scaffold": scaffold_qa["volume_mm3"]}
    for name in ("original", "repair"):
        qa = read(f"{name}_qa")
        if qa is not None:
            volumes[name] = qa["volume_mm3"]
    metrics["volumes_mm3"] = volumes
    plane = read("plane")
    if plane is not None:
        metrics["repair"] = {k: plane.get(k) for k in ("position", "side", "method", "point", "normal",
                                                        "rms_mm", "confidence", "inlier_fraction")}
    metrics["prosthesis"] = {k: v for k, v in prosthesis_qa.get("report", {}).items() if k != "qa"}
    if "scaffold_mesh" in paths and "prosthesis_mesh" in paths:
        _add_properties(metrics, lattice, fabrication, paths["scaffold_mesh"], paths["prosthesis_mesh"],
                        scaffold_qa, prosthesis_qa)
    from mandible_scaffold.checks import porosity_design_warnings

    metrics.setdefault("warnings", []).extend(porosity_design_warnings(metrics))
    for w in metrics.get("warnings", []):
        log.warning("%s", w)
    write_json(metrics, out_metrics)
    return metrics


def run_report_case(case_id: str, case_config: dict, artefacts: dict, input_files: list, benchmark_dir: str | Path,
                    out_provenance: str | Path, out_html: str | Path) -> None:
    """Provenance record and the case report (figures, tables, ``index.html``)."""
    from mandible_scaffold.report.provenance import benchmark_files, write_provenance
    from mandible_scaffold.report.case_report import write_case_report

    record = write_provenance(out_provenance, case_config, list(input_files), benchmark_files(benchmark_dir),
                              case_id=case_id)
    write_case_report(case_id, artefacts, Path(out_html).parent, provenance=record)
