"""Settings of the prosthesis stage; the models live in :mod:`mandible_scaffold.config`."""

from .config import ProsthesisSettings, TeethHUSettings  # noqa: F401
