"""Parsing helpers for the lattice and fabrication settings (the models live in
:mod:`mandible_scaffold.config`)."""

from __future__ import annotations

from typing import Any, Union

from pydantic import ValidationError

from .config import FabricationSettings, LatticeSettings, _format_errors  # noqa: F401
from .errors import ConfigError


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
