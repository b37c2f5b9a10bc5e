"""Settings of the repair model (paper §3.2): defect description, symmetry plane, repair method.

These pydantic models are meant to move into :mod:`mandible_scaffold.config` (section
``defect`` and ``repair`` of a case); until then they live here. All lengths are mm in the
patient frame LPS (x to the patient's left, y posterior, z superior).
"""

from __future__ import annotations

from typing import Literal, Optional

import numpy as np
from pydantic import Field, field_validator, model_validator

from . import tolerances as tol
from .config import StrictModel, Vec3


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


class ResectionPlane(PlaneSpec):
    """One resection plane, as planned for a segmental resection.

    ``point`` lies on the bone (on or inside the mandible, where the saw cuts); the
    direction of ``normal`` does not matter: the segment to rebuild is taken on the side
    of each plane where the other plane's point lies.
    """


class BoxRegion(StrictModel):
    """An axis-aligned box (LPS mm) as the defect region, instead of resection planes."""

    min_mm: Vec3
    max_mm: Vec3

    @model_validator(mode="after")
    def _ordered(self):
        lo, hi = np.asarray(self.min_mm, float), np.asarray(self.max_mm, float)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box corners must be finite")
        if not np.all(hi > lo):
            raise ValueError(f"box max_mm {self.max_mm} must exceed min_mm {self.min_mm} on every axis")
        return self


class DefectSettings(StrictModel):
    """The segment of mandible to rebuild: two resection planes, or a box."""

    planes: Optional[tuple[ResectionPlane, ResectionPlane]] = Field(
        None, description="The two resection planes bounding the segment to rebuild.")
    box: Optional[BoxRegion] = Field(None, description="Alternative to planes: an axis-aligned box region.")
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

    @model_validator(mode="after")
    def _one_kind(self):
        if (self.planes is None) == (self.box is None):
            raise ValueError("give exactly one of 'planes' (two resection planes) or 'box'")
        if self.planes is not None:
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


class HoleFillSettings(StrictModel):
    """Bridging the part of a midline defect that the mirror cannot cover."""

    method: Literal["loft", "poisson"] = Field(
        "loft", description="loft: cross-sections of the stumps lofted along a C1 spline of the arch; "
                            "poisson: screened Poisson surface on stump and loft points (see benchmarks/eval_repair.py).")
    n_sections: int = Field(40, ge=4, le=400, description="Cross-sections of the loft.")
    n_points: int = Field(96, ge=16, le=1024, description="Points per loft cross-section.")
    tangent_length_mm: float = Field(12.0, gt=0, le=40,
                                     description="Length of stump behind each cut used to estimate the arch tangent.")
    poisson_depth: int = Field(9, ge=5, le=12)


class RepairSettings(StrictModel):
    """Repair model: mirror substitution (Positions 1, 2), hole filling (Position 3)."""

    method: Literal["auto", "mirror", "hole_fill"] = Field(
        "auto", description="auto: mirror for a one-sided defect (Position 1 or 2), hole filling for one "
                            "crossing the mid-sagittal plane (Position 3).")
    plane: Optional[PlaneSpec] = Field(None, description="Mid-sagittal plane; default: found automatically.")
    symmetry: SymmetrySettings = SymmetrySettings()
    hole_fill: HoleFillSettings = HoleFillSettings()
    local_registration_mm: float = Field(
        30.0, ge=0, le=200,
        description="Refine the mirror registration on the healthy bone within this distance of the defect "
                    "(0: use the global fit only).")
    seam_width_mm: float = Field(3.0, ge=0, le=15, description="Vertices this close to a seam are smoothed.")
    seam_iterations: int = Field(10, ge=0, le=200, description="Taubin passes at the seams.")
    overlap_mm: float = Field(0.3, gt=0, le=2, description="Overlap of substitute and stump at each seam.")
