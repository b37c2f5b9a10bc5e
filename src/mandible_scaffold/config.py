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

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from . import tolerances as tol
from .errors import ConfigError

CASE_ID_PATTERN = r"^[A-Za-z0-9_-]+$"

Vec3 = tuple[float, float, float]


class StrictModel(BaseModel):
    """Base: unknown keys are errors, values are immutable once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True)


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
    label: Optional[int] = Field(None, ge=1, description="Label value of the mandible; default: every non-zero voxel.")


InputSettings = Annotated[
    Union[PhantomInput, DicomInput, VolumeInput, RawInput, MaskInput], Field(discriminator="kind")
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
    surface: SurfaceSettings = SurfaceSettings()

    @model_validator(mode="after")
    def _window_not_empty(self):
        if not self.hu_min < self.hu_max:
            raise ValueError(f"empty HU window: hu_min ({self.hu_min}) must be below hu_max ({self.hu_max})")
        return self


# --------------------------------------------------------------------------- case and study


class CaseConfig(StrictModel):
    """One patient case: the whole pipeline's settings."""

    case: CaseInfo
    input: InputSettings
    segmentation: SegmentationSettings = SegmentationSettings()


CaseEntry = Union[str, dict[str, Any]]


class StudyConfig(StrictModel):
    """Several cases run by one Snakemake invocation."""

    defaults: dict[str, Any] = Field(default_factory=dict,
                                     description="Sections every case inherits; a case's own keys override them.")
    cases: list[CaseEntry] = Field(min_length=1, description=(
        "Each entry: a path to a case YAML, an inline case mapping, or a mapping with 'from: <case.yaml>' "
        "plus keys that override that file."))


# --------------------------------------------------------------------------- loading


_INPUT_KINDS = {"phantom", "dicom", "volume", "raw", "mask"}


def _format_errors(err: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid configuration ({err.error_count()} problem(s)):"]
    for e in err.errors():
        loc = list(e["loc"])
        if loc[:1] == ["input"] and len(loc) > 1 and loc[1] in _INPUT_KINDS:
            del loc[1]  # the discriminated union's tag is not a key the user wrote
        loc = ".".join(map(str, loc))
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


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, with errors that name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: configuration file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, got {type(data).__name__}")
    return data


def parse_case(data: dict, source: str = "<config>") -> CaseConfig:
    """Validate one case mapping; raise :class:`ConfigError` naming ``source``, key paths and values."""
    try:
        return CaseConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source)) from None


def load_case(path: str | Path) -> CaseConfig:
    """Read and validate one case YAML file."""
    return parse_case(read_yaml(path), str(path))


def load_study(config: dict, source: str = "<snakemake config>") -> dict[str, CaseConfig]:
    """Turn Snakemake's ``config`` dict (one case, or a study) into ``{case_id: CaseConfig}``.

    A mapping with a ``case`` section is a single case; one with ``cases`` is a study.
    Case ids must be unique within a study.
    """
    if "cases" in config:
        try:
            study = StudyConfig.model_validate(config)
        except ValidationError as err:
            raise ConfigError(_format_errors(err, source)) from None
        cases: dict[str, CaseConfig] = {}
        for n, entry in enumerate(study.cases):
            if isinstance(entry, str):
                data, where = read_yaml(entry), entry
            else:
                entry = dict(entry)
                base = entry.pop("from", None)
                where = f"{source}: cases[{n}]" + (f" (from {base})" if base else "")
                data = deep_merge(read_yaml(base), entry) if base else entry
            case = parse_case(deep_merge(study.defaults, data), where)
            if case.case.id in cases:
                raise ConfigError(f"{where}: case id '{case.case.id}' is used twice in the study; ids must be unique")
            cases[case.case.id] = case
        return cases
    if "case" in config:
        case = parse_case(config, source)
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
