"""Settings of the repair stage; the models live in :mod:`mandible_scaffold.config`."""

from .config import (BoxRegion, DefectSettings, HoleFillSettings, PlaneSpec, RepairSettings,  # noqa: F401
                     ResectionPlane, SymmetrySettings, _unit)
