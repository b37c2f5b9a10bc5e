"""Parsing helpers for the lattice and fabrication settings (the models live in
:mod:`mandible_scaffold.config`)."""

from __future__ import annotations

from typing import Any, Union

from .config import FabricationSettings, LatticeSettings, parse_settings


def parse_lattice(data: Union[LatticeSettings, dict[str, Any]], source: str = "lattice") -> LatticeSettings:
    """A validated :class:`LatticeSettings` from a mapping; :class:`ConfigError` naming ``source``."""
    return parse_settings(LatticeSettings, data, source)


def parse_fabrication(data: Union[FabricationSettings, dict[str, Any]],
                      source: str = "fabrication") -> FabricationSettings:
    """A validated :class:`FabricationSettings`; :class:`ConfigError` naming ``source``."""
    return parse_settings(FabricationSettings, data, source)
