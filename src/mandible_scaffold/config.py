"""Case and study configuration: pydantic models, the single source of truth.

A *case* is one YAML mapping with the sections below; a *study* is a mapping with
``cases`` (a list of case files or inline cases) and optional ``defaults`` that every
case inherits and may override. Relative paths are resolved against the working
directory Snakemake runs in (the project root).

The JSON schema in ``config/schema.json`` is generated from these models
(``python -m mandible_scaffold.config --write-schema``) and a test checks it for drift.
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_serializer, model_validator

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import ConfigError

CASE_ID_PATTERN = r"^[A-Za-z0-9_-]+$"

Vec3 = tuple[float, float, float]


class StrictModel(BaseModel):
    """Base: unknown keys are errors, values are immutable once validated, numbers are finite
    (YAML's ``.inf`` and ``.nan`` are refused in every float field, nested ones included)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# --------------------------------------------------------------------------- case


class CaseInfo(StrictModel):
    id: str = Field(pattern=CASE_ID_PATTERN, max_length=80,
                    description="Case identifier; names results/{id}/. Letters, digits, '_' and '-' only.")
    description: str = ""


# --------------------------------------------------------------------------- input


class PhantomDefect(StrictModel):
    """A segment removed from the synthetic mandible, as by a tumour resection."""

    side: Literal["left", "right", "midline"] = Field(
        description="Patient side of the removed segment; 'midline' crosses the symphysis.")
    length_mm: float = Field(40.0, gt=5, le=80, description="Arc length of the removed segment along the arch, mm.")
    center_mm: Optional[float] = Field(
        None, description="Arc-length position of the segment centre from the symphysis, mm (absolute; "
                          "side gives the sign). Default: 35 for left/right, 0 for midline.")


class PhantomSettings(StrictModel):
    """Synthetic head CT: anatomy, pose in the scanner, noise and grid."""

    seed: int = Field(0, ge=0, description="Random seed: same seed, same CT, bit for bit.")
    scale: float = Field(1.0, gt=0.5, lt=1.5, description="Isotropic anatomy scale (1 = adult).")
    rotation_deg: Vec3 = Field((0.0, 0.0, 0.0),
                               description="Head pose in the scanner: rotation about LPS x, y, z (deg), applied x then y then z.")
    translation_mm: Vec3 = (0.0, 0.0, 0.0)
    noise_hu: float = Field(20.0, ge=0, description="Standard deviation of Gaussian image noise, HU.")
    metal: bool = Field(True, description="Add a metal filling (> 3071 HU) with streak artefacts.")
    shape: tuple[int, int, int] = Field((512, 512, 124), description="Grid size (columns, rows, slices).")
    pixel_spacing_mm: float = Field(0.4, gt=0, le=2)
    slice_spacing_mm: float = Field(1.0, gt=0, le=5)
    defect: Optional[PhantomDefect] = None


class PhantomInput(StrictModel):
    kind: Literal["phantom"]
    phantom: PhantomSettings = PhantomSettings()


class DicomInput(StrictModel):
    kind: Literal["dicom"]
    path: Path = Field(description="Folder holding the DICOM series (searched recursively).")
    series_uid: Optional[str] = Field(None, description="SeriesInstanceUID to use when the folder holds several series.")
    on_tilt: Literal["correct", "refuse"] = Field(
        "correct", description="Gantry tilt: resample onto an orthogonal grid, or stop with an error.")
    on_uneven_spacing: Literal["resample", "refuse"] = Field(
        "resample", description="Uneven or missing slices: interpolate onto a regular grid, or stop.")
    resample_spacing_mm: Optional[float] = Field(
        None, gt=0, description="Slice spacing of the regular grid when resampling; default: the smallest spacing found.")
    on_missing_slice: Literal["refuse", "interpolate"] = Field(
        "refuse", description="A slice missing inside the series (a gap of about twice the spacing): stop with an "
                              "error naming its patient z, or interpolate it (invented data: a serious warning, "
                              "accepted by this setting).")
    on_bad_file: Literal["refuse", "skip"] = Field(
        "refuse", description="A file that looks like part of the series but cannot be read (truncated, corrupt): "
                              "stop with an error naming it, or leave it out (dropped data: a serious warning, "
                              "accepted by this setting).")


class VolumeInput(StrictModel):
    kind: Literal["volume"]
    path: Path = Field(description="NIfTI (.nii, .nii.gz) or NRRD (.nrrd, .nhdr) file of HU values.")
    hu_slope: float = 1.0
    hu_offset: float = Field(0.0, description="HU = value * hu_slope + hu_offset.")


class RawInput(StrictModel):
    kind: Literal["raw"]
    path: str = Field(description="One raw file holding the whole volume, or a glob of one file per slice "
                                  "(sorted in natural order: name.2 before name.10).")
    shape: tuple[int, int, int] = Field(description="(columns, rows, slices) of the volume.")
    dtype: str = Field(description="numpy dtype with byte order, e.g. '>i2' (big-endian int16), '<u2'.")
    spacing_mm: Vec3 = Field(description="Voxel size along columns, rows, slices, mm.")
    orientation: str = Field(
        "LPS", pattern=r"^[LRAPSI]{3}$",
        description="Where the column, row and slice axes point in the patient, as three letters "
                    "(e.g. 'LPS': columns to the left, rows to posterior, slices to superior; "
                    "'LPI' for slices from the top of the head down).")
    origin_mm: Vec3 = (0.0, 0.0, 0.0)
    header_bytes: int = Field(0, ge=0, description="Bytes to skip at the start of each file.")
    hu_slope: float = 1.0
    hu_offset: float = Field(0.0, description="HU = value * hu_slope + hu_offset.")
    spacing_note: str = Field("", description="Where the spacing comes from (e.g. an assumption); recorded in outputs.")

    @field_validator("dtype")
    @classmethod
    def _dtype_ok(cls, v: str) -> str:
        import numpy as np
        try:
            dt = np.dtype(v)
        except TypeError as exc:
            raise ValueError(f"not a numpy dtype: {exc}") from None
        if dt.kind not in "iuf":
            raise ValueError("must be an integer or float dtype such as '>i2'")
        return v

    @field_validator("orientation")
    @classmethod
    def _orientation_ok(cls, v: str) -> str:
        axes = sorted({"L": 0, "R": 0, "P": 1, "A": 1, "S": 2, "I": 2}[ch] for ch in v)
        if axes != [0, 1, 2]:
            raise ValueError(f"'{v}': each of L/R, P/A and S/I must appear exactly once (e.g. 'LPS', 'LPI')")
        return v


class MaskInput(StrictModel):
    kind: Literal["mask"]
    path: Path = Field(description="NRRD or NIfTI label volume of the mandible, segmented elsewhere.")
    label: Optional[int] = Field(None, ge=1, description="Label value of the mandible; default: every non-zero voxel of a "
                                                          "mask with one label (a mask with several is refused "
                                                          "without it).")
    threshold: Optional[float] = Field(
        None, description="For a probability or soft mask (float values other than 0 and 1): voxels with a value "
                          ">= threshold are the mandible. Required for such masks, which are refused without it.")
    max_foreground_fraction: float = Field(
        tol.MASK_MAX_FOREGROUND_FRACTION, gt=0, le=1,
        description="Refuse a mask whose foreground fills more than this fraction of its bounding volume (a "
                    "probability map or an inverted mask, not a mandible).")

    @model_validator(mode="after")
    def _label_or_threshold(self):
        if self.label is not None and self.threshold is not None:
            raise ValueError("give either label (integer label volume) or threshold (probability mask), not both")
        return self


class MeshInput(StrictModel):
    """A mandible surface mesh segmented elsewhere (3D Slicer, Mimics, a planning tool).

    Open planar cut faces are capped, loose fragments dropped (and reported); two pieces are kept
    when they are the stumps of a segmental defect. Replaces CT import, segmentation and marching
    cubes: the chain starts at ``original.stl``.
    """

    kind: Literal["mesh"]
    path: Path = Field(description="STL, PLY, OBJ, glTF/GLB or OFF file of the mandible surface.")
    unit_mm: float = Field(1.0, gt=0, description="Millimetres per file unit (1000 for a mesh in metres, "
                                                  "as glTF files usually are).")
    frame: Literal["LPS", "RAS"] = Field(
        "LPS", description="Patient frame of the file's coordinates: LPS (DICOM; 3D Slicer's default since "
                           "4.11) or RAS (x and y flipped on reading).")
    min_fragment_mm3: float = Field(tol.MESH_MIN_FRAGMENT_MM3, ge=0,
                                    description="Pieces whose convex hull holds less than this are loose "
                                                "fragments, dropped and reported, mm^3.")
    cut_planarity_mm: float = Field(tol.MESH_CUT_PLANARITY_MM, gt=0, le=5,
                                    description="A hole whose border lies within this of a plane is a "
                                                "resection cut and is capped flat, mm.")
    small_hole_mm: float = Field(tol.MESH_SMALL_HOLE_MM, ge=0, le=50,
                                 description="A non-planar hole with a border up to this long is closed; "
                                             "longer ones stop the import with an error naming them, mm.")
    node: Optional[Union[str, list[str]]] = Field(
        None, description="The node (or its mesh's name) of a scene file (glTF/GLB, a multi-object OBJ) that is the "
                          "mandible, e.g. \"Resected mandible\" of a planning tool's export; a list joins several. "
                          "Needed when the scene holds several meshes: the error lists them.")
    scene_root: Literal["undo", "keep"] = Field(
        "undo", description="undo: a scene node is placed relative to the root node above it, so the exporter's turn "
                            "into glTF's Y-up frame (and its scale) is undone and the coordinates are the planning "
                            "tool's (then set frame); keep: in the scene's world frame.")

    @model_serializer(mode="wrap")
    def _without_scene_defaults(self, handler):
        # a mesh case without the scene keys dumps as before they existed: no stage reruns for them
        out = handler(self)
        if isinstance(out, dict):
            if out.get("node") is None:
                out.pop("node", None)
            if out.get("scene_root") == "undo":
                out.pop("scene_root", None)
        return out


InputSettings = Annotated[
    Union[PhantomInput, DicomInput, VolumeInput, RawInput, MaskInput, MeshInput], Field(discriminator="kind")
]


# --------------------------------------------------------------------------- segmentation


class SurfaceSettings(StrictModel):
    """Marching cubes and mesh post-processing of the mandible mask."""

    smoothing_iterations: int = Field(10, ge=0, le=200, description="Taubin (volume-preserving) smoothing passes.")
    smoothing_lambda: float = Field(0.5, gt=0, lt=1)
    smoothing_mu: float = Field(-0.53, lt=0, gt=-1)
    target_faces: Optional[int] = Field(None, ge=1000, description="Decimate to about this many triangles; none: keep all.")


class SegmentationSettings(StrictModel):
    """Bone mask by HU window, clean-up, and isolation of the mandible."""

    hu_min: float = Field(tol.BONE_HU_MIN, description="Lower HU bound of bone (paper: 516).")
    hu_max: float = Field(tol.BONE_HU_MAX, description="Upper HU bound of bone (paper: 3071); above it is metal.")
    min_island_mm3: float = Field(50.0, ge=0, description="Bone islands smaller than this are removed, mm^3.")
    fill_cavities: bool = Field(True, description="Fill enclosed cavities (cancellous bone below hu_min) in the mask.")
    seed_mm: Optional[Vec3] = Field(None, description="A point inside the mandible (LPS mm); default: found automatically.")
    max_separation_mm: float = Field(4.0, gt=0, le=15,
                                     description="Largest erosion tried when cutting the mandible free of skull, spine and teeth, mm.")
    method: Literal["auto", "erosion", "shape_prior"] = Field(
        "auto", description="How the mandible is cut free: erosion (progressive erosion and watershed; fine grids), "
                            "shape_prior (the mean mandible fitted to the scan; coarse grids), or auto (shape_prior "
                            "on voxels coarser than 2 mm and wherever the erosion finds no mandible).")
    remove_streak_sheets: bool = Field(
        True, description="Remove streak sheets near metal (bone in the window only one or two slices thick, fanned "
                          "out from fillings); false keeps them (to compare, or for a scan without such artefacts).")
    min_quality: float = Field(tol.QUALITY_MIN_SCORE, ge=0.0, le=1.0,
                               description="Refuse a mandible mask whose plausibility score (0..1: volume, shape, "
                                           "symmetry, condyles, inferior border) is below this.")
    surface: SurfaceSettings = SurfaceSettings()

    @model_validator(mode="after")
    def _window_not_empty(self):
        if not self.hu_min < self.hu_max:
            raise ValueError(f"empty HU window: hu_min ({self.hu_min}) must be below hu_max ({self.hu_max})")
        return self


# --------------------------------------------------------------------------- defect and repair (§3.2)


def _unit(v, what: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(a))
    if not np.all(np.isfinite(a)) or n < 1e-9:
        raise ValueError(f"{what} must be a finite non-zero vector, got {tuple(v)}")
    return tuple((a / n).tolist())


class PlaneSpec(StrictModel):
    """A plane given by a point and a normal (LPS mm); the normal is normalised on reading."""

    point: Vec3 = Field(description="A point on the plane, LPS mm.")
    normal: Vec3 = Field(description="Plane normal (any length but zero), LPS.")

    @field_validator("point")
    @classmethod
    def _finite(cls, v):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"point must be finite, got {v}")
        return v

    @field_validator("normal")
    @classmethod
    def _normal_ok(cls, v):
        return _unit(v, "normal")


class MidSagittalPlane(StrictModel):
    """The mid-sagittal plane, given instead of found: a point and a normal, or three or more
    midline landmarks (e.g. nasion, sella, basion, anterior nasal spine, the chin's midline),
    through which a plane is fitted by least squares.

    Coordinates are mm in ``frame``: LPS (the project's frame, DICOM) or RAS (what 3D Slicer's
    views and markups table show; x and y are negated on reading).
    """

    point: Optional[Vec3] = Field(None, description="A point on the plane (with normal).")
    normal: Optional[Vec3] = Field(None, description="Plane normal, any length but zero (with point).")
    landmarks: Optional[Union[dict[str, Vec3], list[Vec3]]] = Field(
        None, description="Three or more points on the midline, as a list or as {name: point} (names appear "
                          "in the messages); a plane is fitted through them. Instead of point and normal.")
    frame: Literal["LPS", "RAS"] = Field("LPS", description="Patient frame of point, normal and landmarks.")
    markups: Optional[Path] = Field(
        None, exclude=True, description="3D Slicer markups file (.mrk.json) whose point list holds the midline "
                                        "landmarks (read as landmarks in LPS; the file names its own frame).")
    markup: Optional[str] = Field(None, exclude=True, description="Name of the point list in the markups file "
                                                                  "when it holds several.")

    @model_validator(mode="before")
    @classmethod
    def _landmarks_from_markups(cls, data):
        if not isinstance(data, dict) or data.get("markups") is None:
            return data
        from mandible_scaffold.markups import markup_points

        if data.get("landmarks") is not None or data.get("point") is not None or data.get("frame", "LPS") != "LPS":
            raise ValueError("a markups file gives the landmarks and their frame itself: leave out landmarks, "
                             "point, normal and frame")
        rest = {k: v for k, v in data.items() if k not in ("markups", "markup")}
        return {**rest, "landmarks": markup_points(data["markups"], data.get("markup")), "frame": "LPS"}

    @model_validator(mode="after")
    def _one_way(self):
        has_pn = self.point is not None or self.normal is not None
        if self.landmarks is not None and has_pn:
            raise ValueError("give either point and normal or landmarks, not both")
        if self.landmarks is None:
            if self.point is None or self.normal is None:
                raise ValueError("give point and normal (both), or landmarks (three or more midline points)")
            if not np.all(np.isfinite(self.point)):
                raise ValueError(f"point must be finite, got {self.point}")
            _unit(self.normal, "normal")
        else:
            self.fitted()
        return self

    def _lps(self, v) -> np.ndarray:
        a = np.asarray(v, float)
        return a * np.array([-1.0, -1.0, 1.0]) if self.frame == "RAS" else a

    def fitted(self) -> tuple[np.ndarray, np.ndarray, dict]:
        """(point, unit normal, info) in LPS mm; ``info`` says how the plane was given (for plane.json).

        Landmarks: the least-squares plane (centroid, smallest principal axis). Refused when they
        are fewer than three, nearly collinear, one lies more than ``tol.PLANE_LANDMARK_MAX_OFF_MM``
        off their plane, or the plane is not sagittal (normal more than
        ``tol.PLANE_LANDMARK_MAX_TILT_DEG`` from left-right): those are not midline points, or are in
        another frame.
        """
        if self.landmarks is None:
            n = self._lps(self.normal)
            return self._lps(self.point), n / np.linalg.norm(n), {"given_as": f"point and normal ({self.frame})"}
        names, pts = ((list(self.landmarks), list(self.landmarks.values())) if isinstance(self.landmarks, dict)
                      else ([f"#{k + 1}" for k in range(len(self.landmarks))], self.landmarks))
        P = np.array([self._lps(p) for p in pts], float).reshape(-1, 3)
        if len(P) < 3:
            raise ValueError(f"landmarks: {len(P)} given; a plane needs three or more midline points")
        if not np.all(np.isfinite(P)):
            raise ValueError("landmarks must be finite")
        c = P.mean(axis=0)
        _, sv, vt = np.linalg.svd(P - c, full_matrices=False)
        if sv[1] < tol.PLANE_LANDMARK_MIN_SPREAD_MM * np.sqrt(len(P)):
            raise ValueError(f"landmarks {', '.join(names)} lie nearly on one line (spread across it "
                             f"{sv[1] / np.sqrt(len(P)):.1f} mm RMS): give points that span the midline in two "
                             "directions (e.g. nasion, sella and basion, or add the chin)")
        n = vt[2]
        if n[0] < 0:
            n = -n
        off = np.abs((P - c) @ n)
        if off.max() > tol.PLANE_LANDMARK_MAX_OFF_MM:
            each = ", ".join(f"{name} {d:.1f}" for name, d in zip(names, off))
            raise ValueError(f"the landmarks do not lie on one plane: off their least-squares plane by {each} mm "
                             f"(limit {tol.PLANE_LANDMARK_MAX_OFF_MM:g} mm); is every one a midline point, and in the "
                             f"{self.frame} frame?")
        tilt = float(np.degrees(np.arccos(min(1.0, abs(n[0])))))
        if tilt > tol.PLANE_LANDMARK_MAX_TILT_DEG:
            read = ", read from RAS" if self.frame == "RAS" else ""
            raise ValueError(f"the plane through landmarks {', '.join(names)} is not sagittal: its normal "
                             f"{np.round(n, 3).tolist()} (LPS{read}) is {tilt:.0f} deg from left-right "
                             f"(limit {tol.PLANE_LANDMARK_MAX_TILT_DEG:g}); give midline points")
        return c, n, {"given_as": f"{len(P)} landmarks ({self.frame})", "landmarks": dict(zip(names, P.tolist())),
                      "landmark_rms_mm": float(np.sqrt(np.mean(off ** 2))), "landmark_max_off_mm": float(off.max())}


class ResectionPlane(PlaneSpec):
    """One resection plane, as planned for a segmental resection.

    ``point`` lies on the bone (on or inside the mandible, where the saw cuts); the
    direction of ``normal`` does not matter: the segment to rebuild is taken on the side
    of each plane where the other plane's point lies.

    Instead of ``point`` and ``normal`` (LPS): the same in RAS (``frame: RAS``, what 3D Slicer's
    views show), three ``points`` on the cut, two ``points`` and the ``saw_direction``, or a 3D
    Slicer ``markups`` file (a plane node, or a point list on the cut). Each is turned into
    ``point`` and ``normal`` in LPS on reading, so every later stage and file sees the same plane.
    """

    points: Optional[list[Vec3]] = Field(
        None, exclude=True, description="Three points on the cut (their plane), or two with saw_direction; "
                                        "instead of point and normal. In frame.")
    saw_direction: Optional[Vec3] = Field(
        None, exclude=True, description="With two points: the direction the saw blade travels through the bone "
                                        "(it lies in the cut). In frame.")
    markups: Optional[Path] = Field(
        None, exclude=True, description="3D Slicer markups file (.mrk.json): a plane node (its center and normal) "
                                        "or a point list of three or more points on the cut; its own "
                                        "coordinateSystem (LPS or RAS) and units are read from the file.")
    markup: Optional[str] = Field(None, exclude=True, description="Name of the node in the markups file "
                                                                  "when it holds several.")
    frame: Literal["LPS", "RAS"] = Field("LPS", exclude=True,
                                         description="Patient frame of point, normal, points and saw_direction.")
    given_as: Optional[str] = Field(None, exclude=True, description="Set on reading: how the plane was given.")

    @model_validator(mode="before")
    @classmethod
    def _to_point_normal(cls, data):
        if not isinstance(data, dict):
            return data
        from mandible_scaffold.markups import resection_plane_lps

        return resection_plane_lps(data)


class BoxRegion(StrictModel):
    """An axis-aligned box (LPS mm) as the defect region, instead of resection planes."""

    min_mm: Vec3
    max_mm: Vec3
    frame: Literal["LPS", "RAS"] = Field("LPS", exclude=True, description="Patient frame of the corners: RAS "
                                         "corners are turned into the LPS box on reading.")

    @model_validator(mode="before")
    @classmethod
    def _to_lps(cls, data):
        if isinstance(data, dict) and data.get("frame") == "RAS" and data.get("min_mm") and data.get("max_mm"):
            lo, hi = np.asarray(data["min_mm"], float), np.asarray(data["max_mm"], float)
            flip = np.array([-1.0, -1.0, 1.0])
            a, b = lo * flip, hi * flip
            data = {**data, "min_mm": np.minimum(a, b).tolist(), "max_mm": np.maximum(a, b).tolist(), "frame": "LPS"}
        return data

    @model_validator(mode="after")
    def _ordered(self):
        lo, hi = np.asarray(self.min_mm, float), np.asarray(self.max_mm, float)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box corners must be finite")
        if not np.all(hi > lo):
            raise ValueError(f"box max_mm {self.max_mm} must exceed min_mm {self.min_mm} on every axis")
        return self


class ArchSegment(StrictModel):
    """The defect by anatomy: arc length along the mandible's own arch from the symphysis (the
    centreline of the body found on the mesh, :mod:`mandible_scaffold.repair.arch`), cut
    perpendicular to the arch. ``mandible-scaffold plan CASE.yaml`` draws the arch with its ticks."""

    side: Literal["left", "right", "midline"] = Field(
        description="left or right: the segment lies on that side; midline: it crosses the symphysis.")
    from_mm: float = Field(ge=0, le=150, description="Start of the segment, arc length from the symphysis, mm (for "
                                                     "midline: how far it reaches onto the patient's right).")
    to_mm: Optional[float] = Field(
        None, gt=0, le=150, description="End of the segment, mm (for midline: how far onto the left). None (left or "
                                        "right only): one cut at from_mm, everything behind it on that side is "
                                        "rebuilt, up to the condyle (hemimandible).")

    @model_validator(mode="after")
    def _ordered(self):
        if self.side == "midline" and self.to_mm is None:
            raise ValueError("arch.side = midline needs to_mm (how far the segment reaches onto the left)")
        if self.side == "midline" and self.from_mm + self.to_mm < tol.DEFECT_MIN_LENGTH_MM:
            raise ValueError(f"arch: the segment is {self.from_mm + self.to_mm:g} mm long; a resection needs at least "
                             f"{tol.DEFECT_MIN_LENGTH_MM} mm")
        if self.side != "midline" and self.to_mm is not None and self.to_mm - self.from_mm < tol.DEFECT_MIN_LENGTH_MM:
            raise ValueError(f"arch: to_mm ({self.to_mm:g}) must exceed from_mm ({self.from_mm:g}) by at least "
                             f"{tol.DEFECT_MIN_LENGTH_MM} mm")
        if self.side != "midline" and self.from_mm < tol.DEFECT_MIN_LENGTH_MM / 2:
            raise ValueError(f"arch.from_mm = {self.from_mm:g} mm lies at the symphysis; a segment that reaches it "
                             "crosses the midline: use side: midline with from_mm (right) and to_mm (left)")
        return self

    def arcs(self) -> tuple[float, ...]:
        """Signed arc lengths of the cuts (+ = the patient's left), one or two."""
        if self.side == "midline":
            return (-self.from_mm, self.to_mm)
        sign = 1.0 if self.side == "left" else -1.0
        return (sign * self.from_mm,) if self.to_mm is None else (sign * self.from_mm, sign * self.to_mm)


class DefectSettings(StrictModel):
    """The part of the mandible to rebuild: two resection planes (a segment with a stump on each
    side), one resection plane and the side (one stump: ramus, angle, condyle or the whole half
    behind a body cut are gone), or a box."""

    planes: Optional[Union[tuple[ResectionPlane], tuple[ResectionPlane, ResectionPlane]]] = Field(
        None, description="Two resection planes bounding the segment to rebuild; or one plane (with side: left "
                          "or right) when only one stump is left: everything on that side of the mid-sagittal "
                          "plane beyond the cut, away from the symphysis, is rebuilt (up to the condyle).")
    box: Optional[BoxRegion] = Field(None, description="Alternative to planes: an axis-aligned box region.")
    arch: Optional[ArchSegment] = Field(
        None, description="Alternative to planes: the segment by arc length along the mandible's arch; the repair "
                          "stage places the planes perpendicular to the arch and writes them to plane.json.")
    side: Optional[Literal["left", "right", "midline"]] = Field(
        None, description="Expected side of the defect; derived from the region and the symmetry plane, "
                          "and an error is raised when it disagrees.")
    envelope_scale: float = Field(
        tol.DEFECT_ENVELOPE_SCALE, ge=1.0, le=3.0,
        description="The region is restricted to a swept envelope of the stump cross-sections between the "
                    "two plane points, scaled by this factor about their centroid ...")
    envelope_margin_mm: float = Field(
        tol.DEFECT_ENVELOPE_MARGIN_MM, ge=0.0, le=30.0,
        description="... and grown by this margin (mm), so bone between the planes next to the segment is "
                    "inside, bone elsewhere in the slab (other side of the arch, opposite ramus) is not.")
    max_point_distance_mm: float = Field(
        tol.DEFECT_MAX_POINT_DISTANCE_MM, gt=0, le=50,
        description="A plane's point must lie within this distance of the bone cross-section it cuts.")
    max_volume_fraction: float = Field(
        tol.DEFECT_MAX_VOLUME_FRACTION, gt=0, lt=1,
        description="Refuse a region holding more than this fraction of the mandible's volume (or of its "
                    "mirror's), a sign of misplaced planes.")

    @model_serializer(mode="wrap")
    def _without_unused_arch(self, handler):
        # a case without defect.arch dumps as it did before arch existed: the same Snakemake params,
        # so no stage of an existing case reruns for it
        out = handler(self)
        if isinstance(out, dict) and out.get("arch") is None:
            out.pop("arch", None)
        return out

    @model_validator(mode="before")
    @classmethod
    def _side_of_arch(cls, data):
        # the arch names its side; defect.side follows it (and is checked against the region later)
        arch = data.get("arch") if isinstance(data, dict) else None
        if isinstance(arch, dict) and data.get("side") is None and arch.get("side") is not None:
            data = {**data, "side": arch["side"]}
        return data

    @model_validator(mode="after")
    def _one_kind(self):
        if self.arch is not None and (self.planes is not None or self.box is not None):
            raise ValueError("give exactly one of 'planes', 'box' or 'arch'")
        if self.arch is not None:
            if self.side != self.arch.side:
                raise ValueError(f"defect.side = {self.side!r} but arch.side = {self.arch.side!r}")
            return self
        if (self.planes is None) == (self.box is None):
            raise ValueError("give exactly one of 'planes' (two resection planes), 'box' or 'arch'")
        if self.planes is not None and len(self.planes) == 1:
            if self.side not in ("left", "right"):
                raise ValueError("one resection plane describes a defect with one stump (ramus, angle, condyle or "
                                 "the whole half behind the cut): give side: left or right (the side of the "
                                 f"missing part; got {self.side!r}), or a second plane at the other stump")
        elif self.planes is not None:
            a, b = self.planes
            d = float(np.linalg.norm(np.subtract(a.point, b.point)))
            if d < tol.DEFECT_MIN_LENGTH_MM:
                raise ValueError(f"the two plane points are {d:.2f} mm apart; a resection needs at least "
                                 f"{tol.DEFECT_MIN_LENGTH_MM} mm between them")
        return self


class SymmetrySettings(StrictModel):
    """Automatic mid-sagittal plane: reflect, trimmed ICP onto the healthy parts, bisecting plane."""

    n_samples: int = Field(6000, ge=500, le=100000, description="Surface points used for the registration.")
    trim_fraction: float = Field(0.85, gt=0.3, le=1.0,
                                 description="Fraction of closest correspondences kept in each ICP step.")
    max_iterations: int = Field(60, ge=5, le=500)
    inlier_distance_mm: float = Field(2.0, gt=0, le=10,
                                      description="A reflected healthy point within this distance of the "
                                                  "surface counts as an inlier (confidence).")
    min_inlier_fraction: float = Field(
        tol.SYMMETRY_MIN_INLIER_FRACTION, gt=0, le=1,
        description="Stop with an error when fewer healthy points than this fraction are inliers.")
    exclude_margin_mm: float = Field(3.0, ge=0, le=30,
                                     description="Points this close to the defect region are ignored too.")
    seed: int = Field(0, ge=0, description="Random seed of the surface sampling.")
    shape_model: Literal["auto", "on", "off"] = Field(
        "auto", description="One-stump defects: also fit the statistical shape model to the bone left and combine its "
                            "mid-sagittal plane with the arch's by their measured spreads (a serious warning when they "
                            "disagree). auto: for a cut in the body (the whole half behind it), where it measured "
                            "better on the shared masks; on: also for a ramus cut; off: the arch's plane alone.")


class HoleFillSettings(StrictModel):
    """Bridging the part of a midline defect that the mirror cannot cover."""

    method: Literal["loft", "poisson", "shape_model"] = Field(
        "shape_model", description="loft: cross-sections of the stumps lofted along a C1 spline of the arch; "
                            "poisson: screened Poisson surface on stump and loft points; shape_model: the loft plus what "
                            "a chin adds to a loft through its own stump sections (zero at the cuts), from the shapes "
                            "shape_model_fit names. The default: with the atlas it measured better than the loft on the "
                            "14 shared masks, leave-one-patient-out (chin and symphysis height, the same surface "
                            "distances; docs/repair.md). Where it cannot be built the loft is used, with a warning.")
    shape_model_fit: Literal["modes", "mean", "atlas"] = Field(
        "atlas", description="method shape_model only. modes: the model fitted to the bone left (pose, scale and its "
                             "modes), the chin it predicts for this patient; mean: its mean mandible posed and scaled "
                             "onto the bone left, no modes: the population's chin beyond a loft; atlas: the median, "
                             "over the packaged clinical shapes (repair.symphysis_atlas), of what each one's own chin adds "
                             "to its own loft across the same gap (docs/repair.md has all three measured).")
    n_sections: int = Field(40, ge=4, le=400, description="Cross-sections of the loft.")
    n_points: int = Field(96, ge=16, le=1024, description="Points per loft cross-section.")
    tangent_length_mm: float = Field(12.0, gt=0, le=40,
                                     description="Length of stump behind each cut used to estimate the arch tangent.")
    poisson_depth: int = Field(9, ge=5, le=12)


class SkullSettings(StrictModel):
    """With a CT, one stump (issue #28): the skull's glenoid fossae fix the mid-sagittal plane
    (:mod:`mandible_scaffold.repair.skull`). The intact side's fossa, reflected by the bone left's
    plane, is registered onto the other side's skull; the plane is then the least-squares one that
    reflects the intact condyle into the found fossa and keeps the arch's reflection."""

    use: bool = Field(True, description="Use the CT's skull for one-stump defects when the case has a CT (a mask "
                                        "or mesh input has none: then nothing changes).")
    iso_hu: float = Field(tol.SKULL_ISO_HU, ge=100, le=1500, description="Iso-surface of the skull bone, HU.")
    clearance_mm: float = Field(tol.SKULL_CLEARANCE_MM, ge=0.5, le=10,
                                description="Skull points this close to the mandible are left out, mm.")
    template_radius_mm: float = Field(25.0, ge=10, le=50,
                                      description="Skull bone within this of the intact condyle is the fossa "
                                                  "template, mm.")
    max_shift_mm: float = Field(20.0, gt=0, le=40, description="The found fossa at most this far from the "
                                                                "reflected one, mm (else not used).")
    max_rms_mm: float = Field(3.0, gt=0, le=10, description="The fossa registration's trimmed RMS at most this, "
                                                             "mm (else not used).")
    fit: Literal["translation", "rigid"] = Field(
        "translation", description="How the reflected fossa is registered onto the other side's skull: a "
                                   "translation, or a rigid motion (turns too).")
    icp_iterations: int = Field(40, ge=1, le=200, description="Iterations of the fossa registration.")
    fossa_sigma_mm: float = Field(0.1, gt=0, le=20,
                                  description="Uncertainty of the found fossa, mm: the weight of the condyle "
                                              "against the arch in the plane.")
    place_condyle: bool = Field(
        False, description="After the mirror is placed on a plane from the fossae, bend its ramus so the rebuilt "
                          "condyle's centre goes to where the fossa puts it: a smooth field, zero at the cut (the "
                          "seam does not move), the full offset on the condylar head; not applied beyond the bounds "
                          "of tolerances.SKULL_PLACE_* (the note repair_condyle_not_placed). false (default: on 39 OpenKBP "
                          "CTs it measured no better, 72 % within a voxel diagonal either way): the condyle stays "
                          "at the plane's reflection.")
    place_lateral: bool = Field(
        False, description="With place_condyle: move the condyle towards or away from the midline too (the offset's "
                           "component along the plane's normal). false (default: on 39 OpenKBP CTs the lateral part "
                           "worsened the HD95 over the rebuilt half by up to 2.1 mm, without it up to 0.9 mm): only "
                           "its height and front-back position follow the fossa; its distance from the midline "
                           "stays the plane's reflection, which the mid-sagittal plane fixes by symmetry.")


class RepairSettings(StrictModel):
    """Repair model: mirror substitution (Positions 1, 2), hole filling (Position 3)."""

    method: Literal["auto", "mirror", "hole_fill"] = Field(
        "auto", description="auto: mirror for a one-sided defect (Position 1 or 2), hole filling for one "
                            "crossing the mid-sagittal plane (Position 3).")
    plane: Optional[MidSagittalPlane] = Field(
        None, description="Mid-sagittal plane (point and normal, or midline landmarks); default: found "
                          "automatically. Checked against the bone left: the share of it that mirrors onto bone "
                          "must reach symmetry.min_inlier_fraction.")
    symmetry: SymmetrySettings = SymmetrySettings()
    skull: SkullSettings = SkullSettings()
    hole_fill: HoleFillSettings = HoleFillSettings()
    local_registration_mm: float = Field(
        30.0, ge=0, le=200,
        description="Refine the mirror registration on the healthy bone within this distance of the defect "
                    "(0: use the global fit only).")
    seam_width_mm: float = Field(3.0, ge=0, le=15, description="Vertices this close to a seam are smoothed.")
    seam_iterations: int = Field(10, ge=0, le=200, description="Taubin passes at the seams.")
    overlap_mm: float = Field(0.3, gt=0, le=2, description="Overlap of substitute and stump at each seam.")
    fit: Literal["warp", "rigid", "none"] = Field(
        "rigid", description="How the mirrored segment is fitted to the stumps. rigid: one rigid re-fit on the bone "
                             "within local_registration_mm of the defect (two stumps or a box), then (two stumps, one "
                             "side) the mirror's cross-section at each cut morphed onto the stump's, fading out half "
                             "way to the other cut; warp: the re-fit, then a "
                             "rigid fit on each stump and a smooth thin-plate warp between them (see "
                             "benchmarks/eval_repair.py for both); none: the plain reflection. One stump (rigid or "
                             "warp): no re-fit; the stump fit and a morph of the mirror's cross-section at the cut onto "
                             "the stump's fade out beyond the cut (over warp_blend_mm, at most half the way to the far "
                             "end), so the seam has no step and the far end (the condyle) stays at the plain reflection.")
    warp_fit_mm: float = Field(tol.REPAIR_WARP_FIT_MM, gt=2, le=60,
                               description="Stump bone within this distance of a cut is fitted by each stump fit, mm.")
    warp_band_mm: float = Field(tol.REPAIR_WARP_BAND_MM, gt=0, le=20,
                                description="Control points of the warp: mirror vertices this close to a cut, mm.")
    warp_blend_mm: float = Field(tol.REPAIR_WARP_BLEND_MM, gt=0, le=100,
                                 description="One stump: the stump fit and the section morph fade out over this distance "
                                             "beyond the cut (at most half the substitute's reach beyond it), mm.")
    warp_smoothing: float = Field(tol.REPAIR_WARP_SMOOTHING, ge=0,
                                  description="Smoothing of the thin-plate spline (0: exact at every control point).")


# --------------------------------------------------------------------------- prosthesis (§3.3)


class TeethHUSettings(StrictModel):
    """Teeth found by HU in the CT mirrored across the symmetry plane (``teeth: hu``).

    Enamel is the densest tissue of the head (about 2500-3000+ HU; the phantom's is 2850);
    dentine (about 1600-2200 HU) overlaps dense cortical bone (up to about 2000 HU on real
    scans). So teeth are *seeded* by enamel, grown through voxels above ``dentine_min_hu``
    connected to the seeds, but only up to ``reach_mm`` from the enamel (the crown and the
    neck; a grown region cannot run along the cortex), and only the part above the local
    alveolar crest is removed: the crest is taken from the repair model's bone surface next
    to the teeth.
    """

    enamel_min_hu: float = Field(tol.TEETH_ENAMEL_MIN_HU, ge=1000, le=6000,
                                 description="Voxels at or above this are enamel (tooth seeds), HU.")
    dentine_min_hu: float = Field(tol.TEETH_DENTINE_MIN_HU, ge=500, le=6000,
                                  description="Voxels at or above this connected to enamel are tooth, HU. Keep it "
                                              "above the cancellous bone and soft tissue; above the cortex where "
                                              "the scan allows.")
    reach_mm: float = Field(tol.TEETH_REACH_MM, gt=0, le=20,
                            description="Tooth voxels lie at most this far from enamel (crown half-width + neck).")
    mirror: bool = Field(True, description="Use the CT reflected across the symmetry plane (the healthy side's "
                                           "teeth land in the defect); false: the CT as given (pre-operative scan "
                                           "with the teeth still in place).")
    crest_exclusion_mm: float = Field(tol.TEETH_CREST_EXCLUSION_MM, gt=0, le=5,
                                      description="Repair-surface points closer than this to the teeth are tooth "
                                                  "surface, not alveolar bone.")
    crest_shell_mm: float = Field(tol.TEETH_CREST_SHELL_MM, gt=0, le=15,
                                  description="Alveolar bone points are taken up to this far from the teeth.")
    crest_radius_mm: float = Field(tol.TEETH_CREST_RADIUS_MM, gt=0, le=15,
                                   description="The crest under a tooth column is the highest alveolar bone point "
                                               "within this distance across the occlusal direction.")
    clearance_mm: float = Field(tol.TEETH_CLEARANCE_MM, ge=0, le=3,
                                description="The removed crown solid is grown by this (sideways and up, never "
                                            "below the crest), so it clears the tooth surface in the Boolean.")

    @model_validator(mode="after")
    def _order(self):
        if self.dentine_min_hu > self.enamel_min_hu:
            raise ValueError(f"dentine_min_hu ({self.dentine_min_hu}) must not exceed enamel_min_hu "
                             f"({self.enamel_min_hu})")
        if self.crest_shell_mm <= self.crest_exclusion_mm:
            raise ValueError(f"crest_shell_mm ({self.crest_shell_mm}) must exceed crest_exclusion_mm "
                             f"({self.crest_exclusion_mm})")
        return self


class ProsthesisSettings(StrictModel):
    """The regeneration part: repair model ∩ defect region (+ margin), solid, without teeth."""

    margin_mm: float = Field(0.0, ge=0, le=10,
                             description="Overlap into each stump beyond the resection planes, mm.")
    teeth: Literal["auto", "hu", "plane", "none"] = Field(
        "auto", description="auto: hu when the case has a CT, none for a ready mask; hu: remove the crowns found by HU in the mirrored CT above the local alveolar crest; "
                          "plane: remove everything on the occlusal side of occlusal_plane (estimated from the "
                          "alveolar crest in the CT when not given); none: keep the teeth.")
    teeth_hu: TeethHUSettings = TeethHUSettings()
    occlusal_plane: Optional[PlaneSpec] = Field(
        None, description="Cut plane for teeth: plane, LPS mm; its normal points to the occlusal side (removed). "
                          "With teeth: hu its normal, if given, is the occlusal direction.")
    crest_offset_mm: float = Field(0.0, ge=-10, le=10,
                                   description="teeth: plane with an estimated plane: shift it by this along its "
                                               "normal (positive: keep more bone).")
    min_fragment_mm3: float = Field(tol.PROSTHESIS_MIN_FRAGMENT_MM3, ge=0,
                                    description="Separate pieces smaller than this are dropped, mm³.")
    max_shells: int = Field(1, ge=1, le=10, description="Refuse a prosthesis with more solid pieces than this.")


# --------------------------------------------------------------------------- lattice and fabrication (§4)


class TpmsGrading(StrictModel):
    """Porosity graded with the distance from the cut faces (the resection planes), smoothly:
    p(d) = porosity_near + (porosity_far - porosity_near) * smoothstep(d / ramp_mm), d the distance
    (mm) to the nearest plane, smoothstep(u) = 3u^2 - 2u^3 on [0, 1]; the isovalue follows p(d)
    through the unit cell's solved porosity-isovalue relation, so the surface is continuous."""

    planes: list[PlaneSpec] = Field(min_length=1, max_length=4, description=(
        "The cut faces (point and normal, LPS mm, as defect.planes): the stumps the prosthesis meets."))
    porosity_near: float = Field(0.4, gt=0.05, lt=0.95, description="Porosity (fraction) at the cut faces.")
    porosity_far: float = Field(0.75, gt=0.05, lt=0.95, description="Porosity (fraction) from ramp_mm inwards.")
    ramp_mm: float = Field(10.0, gt=0, le=100, description="Distance from the cut faces over which the porosity "
                                                           "goes from porosity_near to porosity_far, mm.")


class TpmsSettings(StrictModel):
    """A triply periodic minimal surface lattice (lattice.kind gyroid, schwarz_p or diamond)."""

    grading: Optional[TpmsGrading] = Field(
        None, description="Graded porosity (then porosity is unused and isovalue must be null); the part is "
                          "meshed as one level set of the graded field, not tiled.")

    form: Literal["sheet", "skeletal"] = Field(
        "sheet", description="'sheet': bone is the wall |g| < c around the minimal surface (two interwoven pore "
                             "labyrinths); 'skeletal': bone is g > c, one labyrinth (the other is pore).")
    period_mm: float = Field(3.0, gt=0, le=50, description="Unit cell edge a (period of the surface), mm.")
    porosity: Optional[float] = Field(
        0.6, gt=0.05, lt=0.95, description="Target porosity (fraction); the isovalue c is solved for it on the meshed "
                                           "unit cell. Give either porosity or isovalue.")
    isovalue: Optional[float] = Field(None, description="The isovalue c itself, instead of a target porosity.")
    chord_tolerance_mm: Optional[float] = Field(
        None, gt=0, description="Largest distance of the unit cell's triangles from the implicit surface, mm; "
                                "default 0.006 x period (tolerances.TPMS_CHORD_TOL_REL), not below 0.02 mm "
                                "(tolerances.TPMS_CHORD_TOL_MIN_MM).")
    decimate: bool = Field(
        True, description="Thin the meshed unit cell to the chord tolerance (half-edge collapses onto its own "
                          "surface vertices, walls kept periodic) before tiling: 2-4x fewer triangles. false: "
                          "tile the level set's cell as meshed.")
    boolean_split: bool = Field(
        False, description="Run the surface cells' one Boolean as two halves on two threads, split at a plane "
                           "inside a column of cells and joined exactly (falls back to one Boolean if the seam "
                           "does not close): the same solid with ~1 % more triangles, about 10 % more work in all; "
                           "slower than one Boolean in every run measured so far, with a core free too (3 mm "
                           "gyroid 1.82 s against 1.55 s; 1 mm 22.3 s against 15.2 s). docs/tpms.md.")

    @model_validator(mode="after")
    def _one_of(self):
        if self.grading is not None:
            if self.isovalue is not None:
                raise ValueError("lattice.tpms: grading sets the isovalue from its porosities; drop isovalue")
            return self
        if (self.porosity is None) == (self.isovalue is None):
            raise ValueError("lattice.tpms: give exactly one of porosity (target, fraction) and isovalue "
                             "(set the other to null)")
        return self


class LatticeSettings(StrictModel):
    """Cartesian lattice of three orthogonal families of n-gonal cylinders (channels), or a TPMS lattice."""

    kind: Literal["cartesian", "gyroid", "schwarz_p", "diamond"] = Field(
        "cartesian", description="'cartesian': the paper's channels (radius_mm, spacing_mm, segments); a TPMS "
                                 "kind: its unit cell from lattice.tpms (radius, spacing and segments unused).")
    tpms: TpmsSettings = TpmsSettings()
    radius_mm: float = Field(1.0, gt=0, le=tol.LATTICE_MAX_RADIUS_MM,
                             description="Channel (cylinder) radius r, mm; pore size is 2r.")
    spacing_mm: float = Field(3.0, gt=0, le=tol.LATTICE_MAX_SPACING_MM, description="Centre-to-centre spacing t of parallel channels, mm; "
                                                     "strut width is t - 2r.")
    segments: int = Field(32, ge=8, le=512, description="Segments n per circle (the channels are n-gonal prisms; "
                                                        "at least 8).")
    frame: Literal["world", "principal", "rotation"] = Field(
        "world", description="Lattice axes: the world (LPS) axes, the prosthesis' principal axes of inertia, "
                             "or the world axes turned by rotation_deg.")
    rotation_deg: Vec3 = Field((0.0, 0.0, 0.0), description="With frame 'rotation': rotation of the lattice about "
                                                           "the world x, y, z axes (deg), applied x then y then z.")
    origin_mm: Optional[Vec3] = Field(
        None, description="A lattice node (crossing of three channels), in lattice-frame mm; default: the centre "
                          "of the prosthesis' bounding box in the lattice frame.")
    max_triangles: int = Field(tol.LATTICE_MAX_TRIANGLES, gt=0,
                               description="Refuse to build a negative or scaffold estimated above this many triangles.")
    max_memory_gb: Optional[float] = Field(
        None, gt=0, description="Refuse to build a scaffold whose estimated peak memory (GB) is above this; "
                                "default: the scaffold rule's resources.mem_mb (no limit when called as a library).")
    negative: Literal["auto", "mesh", "cells"] = Field(
        "auto", description="How the scaffold stage stores the lattice negative (negative.npz, always): 'cells' "
                            "its cell indices only (exact; lattice.NegativeCells.mesh() tiles it), 'mesh' also "
                            "as negative.stl beside it, 'auto' 'mesh' for lattices up to "
                            "negative_mesh_max_triangles, else 'cells'.")
    negative_mesh_max_triangles: int = Field(
        tol.LATTICE_NEGATIVE_MESH_MAX_TRIANGLES, gt=0,
        description="With negative 'auto': largest negative (triangles) also written as negative.stl.")

    @model_validator(mode="after")
    def _struts_exist(self):
        r, t = self.radius_mm, self.spacing_mm
        if not r < t / 2:
            raise ValueError(
                f"radius_mm ({r}) must be below spacing_mm/2 ({t / 2}): with 2r >= t neighbouring parallel channels "
                f"touch or merge, the struts between them vanish and the scaffold falls apart. Use a smaller "
                f"radius or a larger spacing (strut width t - 2r = {t - 2 * r:g} mm)")
        if self.frame != "rotation" and any(self.rotation_deg):
            raise ValueError(f"rotation_deg {self.rotation_deg} is only used with frame 'rotation' "
                             f"(frame is '{self.frame}'); set frame: rotation or drop rotation_deg")
        return self

    def design_dump(self) -> dict:
        """The settings as JSON, without the TPMS keys for a Cartesian lattice (metrics.json as before #30)."""
        if self.kind == "cartesian":
            return self.model_dump(mode="json", exclude={"kind", "tpms"})
        return self.model_dump(mode="json")


class PrintedLattice(StrictModel):
    """The lattice the weighed parts were printed with: masses belong to one design."""

    radius_mm: float = Field(gt=0, description="Channel radius r of the printed scaffold, mm.")
    spacing_mm: float = Field(gt=0, description="Channel spacing t of the printed scaffold, mm.")
    segments: int = Field(32, ge=8, le=512, description="Segments per channel circle of the printed design.")


class FabricationSettings(StrictModel):
    """Measurements of the printed parts and the printer, for the physical porosity (§4.2)."""

    printed_with: Optional[PrintedLattice] = Field(
        None, description="Lattice (r, t, segments) of the parts whose masses are given. When the case's lattice "
                          "differs, the masses are ignored with a warning (they were weighed on another design); "
                          "without it the masses are taken to be of the case's lattice.")

    mass_prosthesis_g: Optional[float] = Field(None, gt=0, description="Mass of the solid (non-porous) printed "
                                                                       "prosthesis, g (paper: 11.9 g).")
    mass_scaffold_g: Optional[float] = Field(None, gt=0, description="Mass of the printed scaffold, g (paper: 4.5 g).")
    beam_diameter_mm: float = Field(0.4, gt=0, description="SLS laser beam (spot) diameter, mm; struts thinner "
                                                          "than this are flagged as not printable.")
    target_physical_porosity: Optional[float] = Field(
        None, gt=0, lt=1, description="Physical porosity (fraction) the compensated design should reach.")
    material_density_g_cm3: Optional[float] = Field(
        None, gt=0, description="Density of the sintered material, g/cm^3; gives the solid mass from the mesh "
                                "volume when mass_prosthesis_g is not measured.")

    @model_validator(mode="after")
    def _masses(self):
        if (self.mass_prosthesis_g is not None and self.mass_scaffold_g is not None
                and not self.mass_scaffold_g < self.mass_prosthesis_g):
            raise ValueError(f"mass_scaffold_g ({self.mass_scaffold_g}) must be below mass_prosthesis_g "
                             f"({self.mass_prosthesis_g}): the scaffold is the prosthesis with pores removed")
        return self


# --------------------------------------------------------------------------- case and study


class CaseConfig(StrictModel):
    """One patient case: the whole pipeline's settings.

    Without ``defect`` the workflow stops at the reconstructed mandible (``original.stl``);
    with it, it goes on to the repair model, prosthesis, scaffold and metrics.
    """

    case: CaseInfo
    input: InputSettings
    segmentation: SegmentationSettings = SegmentationSettings()
    defect: Optional[DefectSettings] = Field(None, description="The segment to rebuild; none: reconstruction only.")
    repair: RepairSettings = RepairSettings()
    prosthesis: ProsthesisSettings = ProsthesisSettings()
    lattice: LatticeSettings = LatticeSettings()
    fabrication: FabricationSettings = FabricationSettings()
    accept_warnings: tuple[str, ...] = Field(
        (), description="Codes of serious warnings to accept for this case (e.g. [segmentation_quality_low]); "
                        "without it a serious warning stops the stage that raised it. Every warning is still "
                        "shown on the console and in the report's 'Check before printing' box.")

    @model_validator(mode="before")
    @classmethod
    def _empty_sections_are_defaults(cls, data):
        # `fabrication:` with nothing under it is YAML null: the user meant "the defaults".
        if isinstance(data, dict):
            data = {k: ({} if v is None and k in _DEFAULTED_SECTIONS else v) for k, v in data.items()}
            if data.get("accept_warnings") is None and "accept_warnings" in data:
                data["accept_warnings"] = ()
        return data

    @model_validator(mode="after")
    def _teeth_need_ct(self):
        if self.input.kind in ("mask", "mesh") and self.prosthesis.teeth == "hu":
            raise ValueError(f"prosthesis.teeth = hu finds the teeth in the CT, but input.kind = {self.input.kind} "
                             "has no CT: "
                             "use teeth: auto (none for a mask), plane with prosthesis.occlusal_plane, or none")
        return self


#: Sections of a case that may be given empty (YAML null) to mean their defaults.
_DEFAULTED_SECTIONS = ("segmentation", "repair", "prosthesis", "lattice", "fabrication")

CaseEntry = Union[str, dict[str, Any]]


class StudyConfig(StrictModel):
    """Several cases run by one Snakemake invocation."""

    defaults: dict[str, Any] = Field(default_factory=dict,
                                     description="Sections every case inherits; a case's own keys override them.")
    cases: list[CaseEntry] = Field(min_length=1, description=(
        "Each entry: a path to a case YAML, an inline case mapping, or a mapping with 'from: <case.yaml>' "
        "plus keys that override that file."))


# --------------------------------------------------------------------------- loading


_INPUT_KINDS = {"phantom", "dicom", "volume", "raw", "mask", "mesh"}


def _format_errors(err: ValidationError, source: str, key_lines: dict | None = None) -> str:
    lines = [f"{source}: invalid configuration ({err.error_count()} problem(s)):"]
    for e in err.errors():
        loc = list(e["loc"])
        if loc[:1] == ["input"] and len(loc) > 1 and loc[1] in _INPUT_KINDS:
            del loc[1]  # the discriminated union's tag is not a key the user wrote
        where = _line_of(key_lines, loc)
        loc = ".".join(map(str, loc)) + (f" (line {where})" if where else "")
        value = e.get("input")
        shown = json.dumps(value, default=str) if not isinstance(value, dict) else "{...}"
        if len(shown) > 80:
            shown = shown[:77] + "..."
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling and section; see config/schema.json for what is allowed)"
        lines.append(f"  - {loc or '<top level>'} = {shown}: {msg}")
    return "\n".join(lines)


def deep_merge(base: dict, override: dict) -> dict:
    """Recursive dict merge; ``override`` wins; lists and scalars are replaced whole."""
    out = copy.deepcopy(base)
    for key, val in override.items():
        if isinstance(val, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], val)
        else:
            out[key] = copy.deepcopy(val)
    return out


def _line_of(key_lines: dict | None, loc: list) -> int | None:
    """Line of the deepest key of ``loc`` that the YAML file holds (None without a map)."""
    if not key_lines:
        return None
    for n in range(len(loc), 0, -1):
        line = key_lines.get(tuple(str(k) for k in loc[:n]))
        if line is not None:
            return line
    return None


def yaml_key_lines(path: str | Path) -> dict[tuple[str, ...], int]:
    """``{key path: 1-based line}`` of every mapping key and list item of a YAML file (empty
    when it cannot be read), so validation errors can point at the line to change."""
    try:
        root = yaml.compose(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return {}
    out: dict[tuple[str, ...], int] = {}
    seen: set[int] = set()

    def walk(node, prefix):
        # an aliased node is walked once, where it is defined (an alias bomb or cycle is no walk)
        if id(node) in seen:
            return
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            for key, val in node.value:
                k = prefix + (str(key.value),)
                out[k] = key.start_mark.line + 1
                walk(val, k)
        elif isinstance(node, yaml.SequenceNode):
            for i, val in enumerate(node.value):
                k = prefix + (str(i),)
                out[k] = val.start_mark.line + 1
                walk(val, k)

    walk(root, ())
    return out


class _CountingLoader(yaml.SafeLoader):
    """PyYAML's safe loader that counts the aliases it composes (an alias is a reference to an
    anchored node; composing is cheap, expanding them into Python objects is what explodes)."""

    aliases = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            self.aliases += 1
        return super().compose_node(parent, index)


def _expanded_nodes(root, children, limit: int) -> int:
    """Nodes of a graph with every shared reference counted each time it is reached (as a
    deep copy or pydantic would build them), memoised per node so a bomb is counted in linear
    time; stops counting above ``limit``. A reference cycle counts as ``limit + 1``."""
    memo: dict[int, int] = {}
    busy: set[int] = set()
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            busy.discard(key)
            memo[key] = min(limit + 1, 1 + sum(memo[id(c)] for c in children(node)))
            continue
        if key in memo:
            continue
        if key in busy:
            return limit + 1
        busy.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in children(node) if id(c) not in memo)
    return memo[id(root)]


def _node_children(node) -> list:
    if isinstance(node, yaml.MappingNode):
        return [n for kv in node.value for n in kv]
    return list(node.value) if isinstance(node, yaml.SequenceNode) else []


def _data_children(obj) -> list:
    if isinstance(obj, dict):
        return [*obj.keys(), *obj.values()]
    return list(obj) if isinstance(obj, (list, tuple, set)) else []


def _too_large(source: str, nodes: int, aliases: int | None = None) -> ConfigError:
    what = (f"{nodes:,} nodes" if nodes <= tol.YAML_MAX_NODES else f"more than {tol.YAML_MAX_NODES:,} nodes "
            f"(or an alias that refers to itself)")
    alias = f" and {aliases:,} aliases (*name)" if aliases is not None else ""
    return ConfigError(f"{source}: the configuration expands to {what}{alias} once its aliases are resolved; a "
                       f"case or study needs a few hundred (limits: {tol.YAML_MAX_NODES:,} nodes, "
                       f"{tol.YAML_MAX_ALIASES:,} aliases). Is it an alias bomb (anchors &a referring to anchors "
                       f"over and over)? Write the sections out, or split the study into case files.")


def check_config_size(data, source: str) -> None:
    """Refuse a loaded configuration (e.g. Snakemake's ``config``, which Snakemake read itself)
    that expands to more than ``tolerances.YAML_MAX_NODES`` values once shared references are
    followed: validating an alias bomb builds every copy (gigabytes)."""
    nodes = _expanded_nodes(data, _data_children, tol.YAML_MAX_NODES)
    if nodes > tol.YAML_MAX_NODES:
        raise _too_large(source, nodes)


def safe_load_bounded(text: str, source: str):
    """``yaml.safe_load`` of ``text`` with a bound on aliases and on the nodes they expand to
    (``tolerances.YAML_MAX_ALIASES``, ``YAML_MAX_NODES``), checked on the composed node graph before
    any Python object is built; :class:`ConfigError` naming ``source`` and the counts."""
    loader = _CountingLoader(text)
    try:
        root = loader.get_single_node()
        if root is None:
            return None
        nodes = _expanded_nodes(root, _node_children, tol.YAML_MAX_NODES)
        if nodes > tol.YAML_MAX_NODES or loader.aliases > tol.YAML_MAX_ALIASES:
            raise _too_large(source, nodes, loader.aliases)
        return loader.construct_document(root)
    finally:
        loader.dispose()


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, with errors that name the file (and the line of a syntax error)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: configuration file not found")
    try:
        data = safe_load_bounded(path.read_text(), str(path))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        start = getattr(exc, "context_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        if start is not None and mark is not None and start.line != mark.line:
            at += f" (in what starts at line {start.line + 1}, column {start.column + 1})"
        what = " ".join(filter(None, [getattr(exc, "context", None), getattr(exc, "problem", None)])) or str(exc)
        raise ConfigError(f"{path}: not valid YAML{at}: {what}. Check the indentation (spaces, not tabs) and "
                          f"the brackets and quotes on that line and the one before.") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, got {type(data).__name__}")
    return data


def parse_settings(model: type[StrictModel], data, source: str, key_lines: dict | None = None):
    """``data`` validated as ``model`` (returned as is when it already is one); a
    :class:`ConfigError` naming ``source``, the key paths (with their line in the file when
    ``key_lines``, :func:`yaml_key_lines`, is given) and the values otherwise."""
    if isinstance(data, model):
        return data
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source, key_lines)) from None


def parse_lattice(data, source: str = "lattice") -> LatticeSettings:
    """A validated :class:`LatticeSettings` from a mapping (or one already validated)."""
    return parse_settings(LatticeSettings, data, source)


def parse_fabrication(data, source: str = "fabrication") -> FabricationSettings:
    """A validated :class:`FabricationSettings` from a mapping (or one already validated)."""
    return parse_settings(FabricationSettings, data, source)


def parse_case(data: dict, source: str = "<config>", key_lines: dict | None = None) -> CaseConfig:
    """Validate one case mapping; raise :class:`ConfigError` naming ``source``, key paths and values."""
    return parse_settings(CaseConfig, data, source, key_lines)


def load_case(path: str | Path) -> CaseConfig:
    """Read and validate one case YAML file."""
    return parse_case(read_yaml(path), str(path), yaml_key_lines(path))


def load_study(config: dict, source: str = "<snakemake config>") -> dict[str, CaseConfig]:
    """Turn Snakemake's ``config`` dict (one case, or a study) into ``{case_id: CaseConfig}``.

    A mapping with a ``case`` section is a single case; one with ``cases`` is a study.
    Case ids must be unique within a study. When ``source`` is the YAML file the config was
    read from, errors give the line of each bad key.
    """
    check_config_size(config, source)
    lines = yaml_key_lines(source) if Path(source).is_file() else {}
    if "cases" in config:
        try:
            study = StudyConfig.model_validate(config)
        except ValidationError as err:
            raise ConfigError(_format_errors(err, source, lines)) from None
        cases: dict[str, CaseConfig] = {}
        for n, entry in enumerate(study.cases):
            if isinstance(entry, str):
                data, where, entry_lines = read_yaml(entry), entry, yaml_key_lines(entry)
            else:
                entry = dict(entry)
                base = entry.pop("from", None)
                where = f"{source}: cases[{n}]" + (f" (from {base})" if base else "")
                if base is not None and not isinstance(base, str):
                    raise ConfigError(f"{where}: 'from' must be the path of a case YAML file, got "
                                      f"{type(base).__name__} {base!r}")
                data = deep_merge(read_yaml(base), entry) if base else entry
                entry_lines = {k[2:]: v for k, v in lines.items() if k[:2] == ("cases", str(n)) and len(k) > 2}
            case = parse_case(deep_merge(study.defaults, data), where, entry_lines)
            if case.case.id in cases:
                raise ConfigError(f"{where}: case id '{case.case.id}' is used twice in the study; ids must be unique")
            cases[case.case.id] = case
        return cases
    if "case" in config:
        case = parse_case(config, source, lines)
        return {case.case.id: case}
    raise ConfigError(f"{source}: neither a case (needs a 'case' section) nor a study (needs 'cases'); "
                      f"top-level keys found: {sorted(config) or 'none'}")


def json_schema() -> dict:
    """JSON schema of a case file and of a study file."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "mandible-scaffold configuration",
        "oneOf": [{"$ref": "#/$defs/CaseConfig"}, {"$ref": "#/$defs/StudyConfig"}],
        "$defs": {
            "CaseConfig": CaseConfig.model_json_schema(),
            "StudyConfig": StudyConfig.model_json_schema(),
        },
    }


SCHEMA_PATH = Path(__file__).resolve().parents[2] / "config" / "schema.json"


def schema_text() -> str:
    return json.dumps(json_schema(), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":  # python -m mandible_scaffold.config --write-schema
    if sys.argv[1:] == ["--write-schema"]:
        SCHEMA_PATH.write_text(schema_text())
        print(f"wrote {SCHEMA_PATH}")
    else:
        print(schema_text())
