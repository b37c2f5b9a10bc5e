"""The symphysis atlas: the clinical masks' own anterior arches, for the chin a loft lacks (issue 27).

A loft between the two stumps of a gap across the midline flattens the arch's front: its chin lies
behind the patient's and its symphysis follows the parasymphyses' height, not the chin's. What a
real chin adds to a loft through its own stump sections, across a given gap, is measured on every
shape of this atlas (:func:`arcs_at_offsets` and :func:`cut_planes` place the same gap on each: its cuts where its
arch is as far from its own mid-sagittal plane as the patient's stumps are from theirs) and the median over the shapes is added to the patient's loft
(``repair.hole_fill.shape_model_fit: atlas``, :func:`repair.model._atlas_residual`).

Why not the shape model's points: its correspondences lie ~2.8 mm apart and meet the masks within
~1.2 mm, which smooths the chin away (measured, docs/repair.md: 27 % of the symphysis heights
within 2 mm from them against 52 % from the masks themselves). So the atlas keeps each clinical
mask's own surface around the symphysis: the mask's marching-cubes surface
(:func:`segmentation.surface.mask_to_mesh`), decimated to ``tol.ATLAS_FACES`` triangles, then the
faces within ``tol.ATLAS_REACH_MM`` of arch length of its midline (:func:`repair.arch.arch_centreline`
about its own mid-sagittal plane, :func:`repair.symmetry.find_symmetry_plane`), with that arch line.
Each shape is used as it is and mirrored across its own plane (a chin is not quite symmetric).

Built from the 14 shared clinical masks (Nikolov et al., "Clinically applicable segmentation of
head and neck anatomy for radiotherapy", arXiv:1809.04430, JMIR 2021; CTs from TCIA, Head-Neck
Cetuximab and TCGA-HNSC; CC BY 4.0): derived, decimated surfaces, not the masks. The OpenKBP
contours are not used: on their 2.7-5.4 mm grids a chin is two or three voxels tall.

``python -m mandible_scaffold.repair.symphysis_atlas build ../shared/data`` writes the packaged file.
Units: LPS mm, each shape in its own scanner frame.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import InputError
from mandible_scaffold.repair.arch import ArchLine, arch_centreline, mandible_frame
from mandible_scaffold.repair.defect import unit

#: The atlas shipped with the package; ``ATLAS_FILE`` is the one the repair loads (an evaluation
#: points it at a leave-one-patient-out copy).
PACKAGED_FILE = Path(__file__).resolve().parents[1] / "data" / "symphysis_atlas.npz"
ATLAS_FILE = PACKAGED_FILE


@dataclass(frozen=True)
class AtlasShape:
    """One shape: ``mesh`` (its anterior arch, open at ``±tol.ATLAS_REACH_MM``, LPS mm), ``line`` its
    arch centreline (s = 0 on its own mid-sagittal plane, + its left), ``name`` and ``patient``
    (both annotators of a case, and a mirror, are the same patient)."""

    name: str
    patient: str
    mesh: trimesh.Trimesh
    line: ArchLine

    def mirrored(self) -> "AtlasShape":
        """The shape reflected across its own mid-sagittal plane (its left becomes its right)."""
        p0, n = np.asarray(self.line.plane["point"], float), unit(self.line.plane["normal"])
        R = np.eye(3) - 2.0 * np.outer(n, n)
        v = (self.mesh.vertices - p0) @ R + p0
        mesh = trimesh.Trimesh(v, self.mesh.faces[:, ::-1], process=False)
        ln = self.line
        # s -> -s: the reflected line runs the other way, so its +s tangent is the reflected one turned
        line = ArchLine(s=-ln.s[::-1], points=((ln.points - p0) @ R + p0)[::-1],
                        tangents=-(ln.tangents @ R)[::-1], frame=mandible_frame(ln.plane), plane=ln.plane)
        return AtlasShape(self.name + "~m", self.patient, mesh, line)


def atlas_shape(mesh: trimesh.Trimesh, plane: dict, name: str, patient: str) -> AtlasShape:
    """The atlas entry of an intact mandible ``mesh`` (closed, LPS mm) about its mid-sagittal
    ``plane``: decimated, then the faces whose vertices lie within ``tol.ATLAS_REACH_MM`` of arch
    length of the midline (each vertex at the arc length of its nearest centreline point)."""
    from mandible_scaffold.segmentation.surface import _decimate

    line = arch_centreline(mesh, plane)
    if line.extent_mm < tol.ATLAS_REACH_MM:
        raise InputError(f"symphysis atlas, {name}: its arch reaches only {line.extent_mm:.0f} mm from the midline, "
                         f"less than the atlas's {tol.ATLAS_REACH_MM:g} mm")
    if len(mesh.faces) > tol.ATLAS_FACES:
        mesh = _decimate(mesh, tol.ATLAS_FACES)
    grid, pts = _sampled(line, 0.25)
    _, nearest = cKDTree(pts).query(mesh.vertices)
    near = np.abs(grid[nearest]) <= tol.ATLAS_REACH_MM
    keep = near[mesh.faces].all(axis=1)
    sub = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    sub.remove_unreferenced_vertices()
    return AtlasShape(name, patient, sub, line)


def save_atlas(shapes: list[AtlasShape], path=ATLAS_FILE, **meta) -> None:
    """Write ``shapes`` as one npz (vertices float32, offsets into the stacked arrays)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    nv = np.cumsum([0] + [len(s.mesh.vertices) for s in shapes])
    nf = np.cumsum([0] + [len(s.mesh.faces) for s in shapes])
    nl = np.cumsum([0] + [len(s.line.s) for s in shapes])
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")      # two writers of one path never share a temporary
    np.savez_compressed(
        tmp, names=np.array([s.name for s in shapes]), patients=np.array([s.patient for s in shapes]),
        vertices=np.vstack([s.mesh.vertices for s in shapes]).astype(np.float32),
        faces=np.vstack([s.mesh.faces for s in shapes]).astype(np.int32), vertex_offsets=nv, face_offsets=nf,
        line_s=np.concatenate([s.line.s for s in shapes]), line_points=np.vstack([s.line.points for s in shapes]),
        line_tangents=np.vstack([s.line.tangents for s in shapes]), line_offsets=nl,
        plane_points=np.array([s.line.plane["point"] for s in shapes]),
        plane_normals=np.array([s.line.plane["normal"] for s in shapes]),
        **{k: np.asarray(v) for k, v in meta.items()})
    tmp.replace(path)


def load_atlas(path=None, exclude_patients=(), mirrored: bool = True) -> list[AtlasShape]:
    """The atlas's shapes (and, with ``mirrored``, each also reflected), without those of
    ``exclude_patients`` (leave-one-patient-out evaluation)."""
    path = Path(path or ATLAS_FILE)
    if not path.exists():
        raise InputError(f"symphysis atlas: {path} not found; build it with python -m "
                         "mandible_scaffold.repair.symphysis_atlas build <shared data folder>, or use "
                         "repair.hole_fill.shape_model_fit: modes")
    out = []
    with np.load(path) as z:
        nv, nf, nl = z["vertex_offsets"], z["face_offsets"], z["line_offsets"]
        for i, (name, patient) in enumerate(zip(z["names"], z["patients"])):
            if str(patient) in exclude_patients:
                continue
            v = z["vertices"][nv[i]:nv[i + 1]].astype(float)
            f = z["faces"][nf[i]:nf[i + 1]].astype(np.int64)
            plane = {"point": z["plane_points"][i].tolist(), "normal": z["plane_normals"][i].tolist()}
            sl = slice(nl[i], nl[i + 1])
            line = ArchLine(s=z["line_s"][sl], points=z["line_points"][sl], tangents=z["line_tangents"][sl],
                            frame=mandible_frame(plane), plane=plane)
            shape = AtlasShape(str(name), str(patient), trimesh.Trimesh(v, f, process=False), line)
            out += [shape, shape.mirrored()] if mirrored else [shape]
    if not out:
        raise InputError(f"symphysis atlas {path}: no shape left after excluding {sorted(exclude_patients)}")
    return out


def _sampled(line: ArchLine, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """``(s (n,), points (n, 3))``: the centreline every ``step_mm`` of arc length, interpolated."""
    grid = np.arange(line.s[0], line.s[-1], step_mm)
    return grid, np.array([np.interp(grid, line.s, line.points[:, j]) for j in range(3)]).T


def arc_length_of(line: ArchLine, point) -> float:
    """Signed arc length (mm) of the centreline point nearest ``point`` (3,)."""
    grid, pts = _sampled(line, 0.1)
    return float(grid[int(np.argmin(np.linalg.norm(pts - np.asarray(point, float), axis=1)))])


def arcs_at_offsets(line: ArchLine, offsets) -> list[float]:
    """The signed arc lengths (mm) where the centreline first reaches each lateral ``offset`` (mm
    from its mid-sagittal plane, + left) going out from the midline; an ``InputError`` where it never
    does (the shape is skipped: its arch ends before the patient's cut). How a patient's gap is placed on an atlas shape: the arc length of a cut cannot be read on
    the patient's own line, whose span across the gap is a bridge (a Hermite curve between the
    stumps, 35-40 % shorter than the arch it replaces on the shared masks)."""
    grid, pts = _sampled(line, 0.1)
    lateral = (pts - np.asarray(line.plane["point"], float)) @ line.frame[0]
    out = []
    for x in offsets:
        side = grid >= 0 if x >= 0 else grid <= 0
        g, lat = grid[side], lateral[side]
        order = np.argsort(np.abs(g))
        g, lat = g[order], lat[order]
        past = np.flatnonzero(np.sign(x) * lat >= abs(x))
        if not len(past):
            raise InputError(f"its arch does not reach {x:+.1f} mm from its mid-sagittal plane "
                             f"(at most {np.max(np.sign(x) * lat):.1f} mm on that side)")
        out.append(float(g[past[0]]))
    return out


def cut_planes(shape: AtlasShape, arcs) -> list[tuple[np.ndarray, np.ndarray]]:
    """The gap's two cuts at signed arc lengths ``arcs`` (mm) on ``shape``: ``[(point, normal), ...]``,
    each perpendicular to its arch, the normal pointing out of its stump into the gap (as
    :func:`repair.defect.stump_section` takes it)."""
    a, b = (float(x) for x in arcs)
    out = []
    for s0, other in ((a, b), (b, a)):
        p, t = shape.line.at(s0)
        out.append((p, t * np.sign(other - s0)))
    return out


# --------------------------------------------------------------------------- build


def build_atlas(shared: Path, out: Path = ATLAS_FILE) -> dict:
    """Mesh, decimate and clip every clinical mask under ``shared/mandible_masks`` and write the atlas."""
    from mandible_scaffold.config import RepairSettings
    from mandible_scaffold.ct.readers import read_volume_file
    from mandible_scaffold.repair.shape_model import training_shapes
    from mandible_scaffold.repair.symmetry import find_symmetry_plane
    from mandible_scaffold.segmentation.surface import mask_to_mesh

    shapes, t0 = [], time.perf_counter()
    for name, patient, path in training_shapes(Path(shared), openkbp=0):
        vol = read_volume_file(path)
        mesh = mask_to_mesh(vol.with_data(vol.data > 0))
        fit = find_symmetry_plane(mesh, exclude=None, settings=RepairSettings().symmetry)
        plane = {"point": list(map(float, fit["point"])), "normal": list(map(float, fit["normal"]))}
        shapes.append(atlas_shape(mesh, plane, name, patient))
        print(f"{name}: {len(shapes[-1].mesh.faces)} faces within {tol.ATLAS_REACH_MM:g} mm of its midline", flush=True)
    if not shapes:
        raise InputError(f"symphysis atlas: no clinical mask (validation_*.nrrd) under {Path(shared) / 'mandible_masks'}")
    save_atlas(shapes, out, reach_mm=tol.ATLAS_REACH_MM, faces_target=tol.ATLAS_FACES,
               source="Nikolov et al., arXiv:1809.04430 (JMIR 2021), CC BY 4.0: surfaces derived from the masks")
    return {"shapes": len(shapes), "patients": len({s.patient for s in shapes}),
            "faces": int(sum(len(s.mesh.faces) for s in shapes)), "seconds": time.perf_counter() - t0,
            "bytes": Path(out).stat().st_size}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mandible_scaffold.repair.symphysis_atlas", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build the atlas from the shared clinical masks")
    b.add_argument("shared", type=Path, help="the shared data folder (holds mandible_masks/)")
    b.add_argument("--out", type=Path, default=ATLAS_FILE, help="where to write it (default: the packaged file)")
    args = ap.parse_args(argv)
    print(build_atlas(args.shared, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
