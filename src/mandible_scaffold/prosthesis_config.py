"""Settings of the prosthesis stage (paper §3.3): cut, margin, cavities, teeth.

Meant to move into :mod:`mandible_scaffold.config` (section ``prosthesis`` of a case); until
then it lives here. Lengths are mm, HU Hounsfield units, frame LPS.
"""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import Field, model_validator

from . import tolerances as tol
from .config import StrictModel
from .repair_config import PlaneSpec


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
    teeth: Literal["hu", "plane", "none"] = Field(
        "hu", description="hu: remove the crowns found by HU in the mirrored CT above the local alveolar crest; "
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
