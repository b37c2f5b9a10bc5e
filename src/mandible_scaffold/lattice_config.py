"""Settings of the scaffold lattice (paper §4.1) and of the fabrication analysis (§4.2).

Pydantic models in the house style (:class:`mandible_scaffold.config.StrictModel`); they are kept
here until they are moved into ``config.py`` (sections ``lattice`` and ``fabrication`` of a case).
"""

from __future__ import annotations

from typing import Any, Literal, Optional, Union

from pydantic import Field, ValidationError, model_validator

from . import tolerances as tol
from .config import StrictModel, Vec3, _format_errors
from .errors import ConfigError


class LatticeSettings(StrictModel):
    """Cartesian lattice of three orthogonal families of n-gonal cylinders (channels)."""

    radius_mm: float = Field(1.0, gt=0, description="Channel (cylinder) radius r, mm; pore size is 2r.")
    spacing_mm: float = Field(3.0, gt=0, description="Centre-to-centre spacing t of parallel channels, mm; "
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


class FabricationSettings(StrictModel):
    """Measurements of the printed parts and the printer, for the physical porosity (§4.2)."""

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


def parse_lattice(data: Union[LatticeSettings, dict[str, Any]], source: str = "lattice") -> LatticeSettings:
    """A validated :class:`LatticeSettings` from a mapping; :class:`ConfigError` naming ``source``."""
    if isinstance(data, LatticeSettings):
        return data
    try:
        return LatticeSettings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source)) from None


def parse_fabrication(data: Union[FabricationSettings, dict[str, Any]],
                      source: str = "fabrication") -> FabricationSettings:
    """A validated :class:`FabricationSettings`; :class:`ConfigError` naming ``source``."""
    if isinstance(data, FabricationSettings):
        return data
    try:
        return FabricationSettings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source)) from None
