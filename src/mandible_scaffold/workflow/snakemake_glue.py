"""Glue between Snakemake and the library: the study's cases, per-stage params and code hashes.

Nothing here computes anything about bone; it keeps the Snakefile and rules free of logic.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import hashlib
import importlib.util
import inspect
import json
import logging
import math
import re
import sys
import time
import traceback
import warnings
from pathlib import Path

from mandible_scaffold import tolerances as tol
from mandible_scaffold.config import CaseConfig, load_study, read_yaml
from mandible_scaffold.errors import ConfigError, ScaffoldError

DEFAULT_CONFIG = Path("config") / "config.yaml"
#: What Snakemake takes for a path variable in an input path (snakemake.pathvars.PATHVAR_REGEX).
_PATHVAR = re.compile(r"<[a-z][a-z0-9_]*>")

#: Library modules each stage's result depends on. A change to any of these files
#: changes the stage's ``code`` param, which makes Snakemake rerun that stage
#: (Snakemake does not look inside an installed package by itself).
STAGE_MODULES: dict[str, tuple[str, ...]] = {
    "phantom": ("ct.phantom", "ct.dicom_writer", "ct.volume"),
    "import_ct": ("ct.readers", "ct.dicom_writer", "ct.volume"),
    "segment": ("segmentation.isolation", "ct.readers", "ct.volume"),
    "reconstruct": ("segmentation.surface", "meshqa", "ct.volume"),
    "import_mesh": ("repair.meshinput", "meshqa"),
    "repair": ("repair.model", "repair.defect", "repair.symmetry", "repair.skull", "segmentation.surface", "meshqa",
               "ct.volume"),
    "prosthesis": ("scaffold.prosthesis", "repair.defect", "repair.symmetry", "segmentation.surface", "meshqa",
                   "ct.volume"),
    "scaffold": ("scaffold.lattice", "meshqa"),
    "metrics": ("scaffold.analysis", "scaffold.porosity", "scaffold.properties"),
    "export": ("scaffold.export",),
    "report_case": ("report.case_report", "report.render", "report.provenance", "meshqa", "report.viewer"),
    "plan": ("repair.arch", "report.plan", "repair.symmetry"),
}

#: The entry point in :mod:`mandible_scaffold.workflow.pipeline` of each stage.
STAGE_ENTRY = {stage: f"run_{stage}" for stage in STAGE_MODULES}

WILDCARD_CASE = r"[A-Za-z0-9_-]+"


#: Modules left out of the import closure: the settings models (settings are params of their
#: own, section by section, so editing config.py reruns nothing by itself).
CLOSURE_EXCLUDED = frozenset({"config"})


def code_hash(stage: str) -> str:
    """SHA-256 (16 hex) of the code a stage runs: its pipeline entry and every library module it
    imports, directly or through other modules (:func:`stage_modules`).

    Settings are not part of it (they are params of their own, section by section), so
    editing config.py or another stage's entry point reruns nothing by itself.
    """
    from mandible_scaffold.workflow import pipeline

    h = hashlib.sha256()
    for name in stage_modules(stage):
        h.update(name.encode())
        h.update(module_file(name).read_bytes())
    for name in _entry_helpers(pipeline, STAGE_ENTRY[stage]):  # the entry first, then its helpers
        h.update(inspect.getsource(getattr(pipeline, name)).encode())
    return h.hexdigest()[:16]


def _entry_helpers(pipeline, entry: str) -> list[str]:
    """The entry function and the private pipeline helpers it calls (``_load_mesh``, ...),
    transitively: their source is part of the stage's code."""
    import ast

    seen, todo = [], [entry]
    while todo:
        name = todo.pop(0)
        if name in seen:
            continue
        seen.append(name)
        tree = ast.parse(inspect.getsource(getattr(pipeline, name)).lstrip())
        todo += sorted({n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id != name
                        and inspect.isfunction(getattr(pipeline, n.id, None))
                        and getattr(pipeline, n.id).__module__ == pipeline.__name__})
    return seen


def stage_modules(stage: str) -> list[str]:
    """Library modules a stage's result depends on, sorted: the transitive closure of the imports
    inside the package, from the stage's pipeline entry (the pipeline-level names its body uses,
    the modules it imports) and :data:`STAGE_MODULES`, without :data:`CLOSURE_EXCLUDED`."""
    from mandible_scaffold.workflow import pipeline

    roots = set(STAGE_MODULES.get(stage, ())) | _entry_imports(pipeline, STAGE_ENTRY[stage])
    return sorted(import_closure(roots))


def import_closure(roots) -> set[str]:
    """``roots`` and every package module they import, at module level or inside functions,
    followed transitively; names relative to the package (``"lattice"``)."""
    seen: set[str] = set()
    todo = [r for r in roots if r not in CLOSURE_EXCLUDED]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo += [m for m in _module_imports(name) if m not in seen and m not in CLOSURE_EXCLUDED]
    return seen


def _package_name(module: str | None, level: int, current: str) -> str | None:
    """``from <level dots><module> import ...`` in package module ``current`` -> a name relative
    to the package (or None when it points outside it)."""
    pkg = "mandible_scaffold"
    if level:
        base = importlib.util.resolve_name("." * level + (module or ""), f"{pkg}.{current}".rpartition(".")[0])
    else:
        base = module or ""
    if base == pkg:
        return ""
    return base[len(pkg) + 1:] if base.startswith(pkg + ".") else None


def _imports_of_tree(tree, current: str) -> set[str]:
    import ast

    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = _package_name(node.module, node.level, current)
            if base is None:
                continue
            for alias in node.names:
                # `from mandible_scaffold import tolerances` names a module; `from mandible_scaffold.x import f` names module x
                sub = f"{base}.{alias.name}" if base else alias.name
                if _is_module(sub):
                    out.add(sub)
                elif base and _is_module(base):  # a missing module fails the stage itself, not the hash
                    out.add(base)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                rel = _package_name(alias.name, 0, current)
                if rel and _is_module(rel):
                    out.add(rel)
    return out


def _is_module(name: str) -> bool:
    root = Path(__file__).resolve().parents[1]
    return (root / (name.replace(".", "/") + ".py")).is_file() or (root / name.replace(".", "/") / "__init__.py").is_file()


def _module_imports(name: str) -> set[str]:
    return set(_imports_of_source(module_file(name).read_text(), name))


@functools.lru_cache(maxsize=512)
def _imports_of_source(text: str, current: str) -> frozenset[str]:
    """:func:`_imports_of_tree` of a module's source, remembered by its text: every stage's hash
    walks the same modules; parsed again for each of the 11 stages, the hashes took 1.2 s of every
    ``snakemake`` call (a dry run, or each job on a cluster), parsed once 0.8 s."""
    import ast

    return frozenset(_imports_of_tree(ast.parse(text), current))


@functools.lru_cache(maxsize=8)
def _parsed(text: str):
    import ast

    return ast.parse(text)


def _entry_imports(pipeline, entry: str) -> set[str]:
    """Modules an entry function of :mod:`pipeline` uses: those it imports in its body, and those
    whose names, imported at the top of pipeline.py, appear in it."""
    import ast

    func = ast.parse(inspect.getsource(getattr(pipeline, entry)).lstrip())
    out = _imports_of_tree(func, "workflow.pipeline")
    used = {n.id for n in ast.walk(func) if isinstance(n, ast.Name)}
    top = _parsed(Path(pipeline.__file__).read_text())
    for node in top.body:
        if isinstance(node, ast.ImportFrom):
            base = _package_name(node.module, node.level, "workflow.pipeline")
            if base and _is_module(base) and any((a.asname or a.name) in used for a in node.names):
                out.add(base)
    return out


def configfiles_from_argv(argv=None) -> list[str]:
    """The files after ``--configfile``/``--configfiles`` on a Snakemake command line."""
    argv = list(sys.argv if argv is None else argv)
    out, taking = [], False
    for arg in argv[1:]:
        if arg in ("--configfile", "--configfiles"):
            taking = True
        elif arg.startswith(("--configfile=", "--configfiles=")):
            out.append(arg.split("=", 1)[1])
            taking = False
        elif arg.startswith("-"):
            taking = False
        elif taking:
            out.append(arg)
    return out


def config_source(config: dict, configfiles=None) -> str:
    """What to call Snakemake's ``config`` in error messages: the one config file it was read
    from (when its content is exactly ``config``), else the files, else ``<snakemake config>``."""
    files = [str(f) for f in (configfiles_from_argv() if configfiles is None else configfiles)]
    if len(files) == 1 and Path(files[0]).is_file():
        try:
            if read_yaml(files[0]) == dict(config):
                return files[0]
        except ConfigError:     # the file itself is refused (an alias bomb): it is what to name
            return files[0]
        return f"{files[0]} (with --config overrides)"
    if files:
        return f"<snakemake config from {', '.join(files)}>"
    return "<snakemake config>"


def module_file(name: str) -> Path:
    """Source file of library module ``mandible_scaffold.<name>``."""
    spec = importlib.util.find_spec(f"mandible_scaffold.{name}")
    if spec is None or spec.origin is None:
        raise ConfigError(f"library module mandible_scaffold.{name} not found (is the package installed?)")
    return Path(spec.origin)


class Study:
    """The cases of one Snakemake run, validated up front (a bad case file stops the dry run)."""

    def __init__(self, cases: dict[str, CaseConfig]):
        self.cases = cases
        self._sources: dict[str, list[str]] = {}

    @classmethod
    def from_snakemake(cls, config: dict, configfiles=None) -> "Study":
        """Build from Snakemake's ``config``; empty means the built-in sample study.

        ``configfiles``: the ``--configfile`` files (default: read from the command line), so
        that errors name the file and line instead of Snakemake's merged config."""
        if config:
            return cls(load_study(dict(config), config_source(config, configfiles)))
        return cls(load_study(read_yaml(DEFAULT_CONFIG), str(DEFAULT_CONFIG)))

    @property
    def ids(self) -> list[str]:
        return list(self.cases)

    def __getitem__(self, case_id: str) -> CaseConfig:
        return self.cases[case_id]

    def section(self, case_id: str, path: str, exclude: tuple[str, ...] = ()) -> dict:
        """Settings at a dotted ``path`` of one case as a JSON-ready dict (a rule's params:
        Snakemake reruns the rule when they change). ``exclude`` drops sub-sections that
        belong to another stage."""
        obj = self.cases[case_id]
        for part in path.split("."):
            obj = getattr(obj, part)
            if obj is None and part == "defect":
                # a target of a later stage asked for by name (results/<case>/plane.json) on an
                # intact case: say so instead of an AttributeError in Snakemake's input function
                raise ConfigError(
                    f"case '{case_id}' has no defect: the repair and every stage after it need one "
                    f"(defect.planes with defect.side, or defect.region); an intact case runs to "
                    f"results/{case_id}/original.stl and its report")
        data = json.loads(obj.model_dump_json())
        return {k: v for k, v in data.items() if k not in exclude}

    def segment_source(self, case_id: str) -> dict:
        """What the segmentation stage needs of ``input``: all of it for a ready mask,
        only the kind otherwise (CT reading settings reach it through ct.nrrd)."""
        inp = self.cases[case_id].input
        return self.section(case_id, "input") if inp.kind == "mask" else {"kind": inp.kind}

    def ids_with_input(self, *kinds: str) -> list[str]:
        return [cid for cid, c in self.cases.items() if c.input.kind in kinds]

    def ct_source(self, case_id: str) -> list[str]:
        """Files the import stage reads (so Snakemake reruns it when they change).

        Listed once per case: several rules ask, and a DICOM folder may hold thousands of files."""
        if case_id not in self._sources:
            self._sources[case_id] = self._list_ct_source(case_id)
        return self._sources[case_id]

    def _list_ct_source(self, case_id: str) -> list[str]:
        inp = self.cases[case_id].input
        if inp.kind == "phantom":
            return [f"results/{case_id}/phantom"]
        if inp.kind == "mask":
            return []
        if inp.kind == "dicom":
            root = Path(inp.path)
            if not root.is_dir():
                from mandible_scaffold.ct.readers import volume_file_hint

                raise ConfigError(f"case '{case_id}': input.path = '{inp.path}' is not a folder "
                                  f"(run from the project root; relative paths are relative to it)"
                                  + volume_file_hint(root))
            # Snakemake expands "<name>" in input paths as a path variable and stops on an unknown
            # one (a stray "<script>.html" beside the slices): such names are left out of the
            # rule's inputs; the reader still sees the folder and reads or skips them like any file
            return sorted(str(p) for p in root.rglob("*") if p.is_file() and not _PATHVAR.search(str(p)))
        if inp.kind == "raw":
            files = sorted(glob.glob(inp.path))
            if not files:
                raise ConfigError(f"case '{case_id}': input.path = '{inp.path}' matches no file")
            return files
        if not Path(inp.path).is_file():
            raise ConfigError(f"case '{case_id}': input.path = '{inp.path}' not found")
        return [str(inp.path)]

    def mesh_source(self, case_id: str) -> dict[str, str]:
        """Input of the mesh import: the case's mesh file; for any other kind a file no rule makes,
        so Snakemake builds ``original.stl`` by the reconstruct rule instead (see rules/mesh.smk)."""
        inp = self.cases[case_id].input
        if inp.kind != "mesh":
            return {"mesh": f"results/{case_id}/.input-kind-{inp.kind}-is-not-a-mesh"}
        if not Path(inp.path).is_file():
            raise ConfigError(f"case '{case_id}': input.path = '{inp.path}' not found (relative paths are "
                              "relative to the project root)")
        return {"mesh": str(inp.path)}

    def has_defect(self, case_id: str) -> bool:
        return self.cases[case_id].defect is not None

    def max_pieces(self, case_id: str) -> int:
        """Shells the reconstructed mandible may have: a segmental defect (two planes, a box, the
        phantom's) leaves two stumps; one plane and the side leave one, so a second piece there is
        not bone of the mandible (it once went through to the repair, which failed on it)."""
        case = self.cases[case_id]
        phantom_defect = case.input.kind == "phantom" and case.input.phantom.defect is not None
        one_stump = case.defect is not None and (
            (case.defect.planes is not None and len(case.defect.planes) == 1)
            or (case.defect.arch is not None and case.defect.arch.to_mm is None))
        return 2 if ((case.defect is not None and not one_stump) or phantom_defect) else 1

    def targets(self) -> list[str]:
        """Final files of every case: the reconstruction, and with a defect the scaffold, its
        print files and metrics; each case's report."""
        out = []
        for cid in self.cases:
            base = f"results/{cid}"
            out += [f"{base}/original.stl", f"{base}/report/index.html"]
            if self.has_defect(cid):
                out += [f"{base}/metrics.json", f"{base}/scaffold.3mf"]
        return out

    def repair_inputs(self, case_id: str) -> dict[str, str]:
        """The original mandible, and the CT when the case has one and ``repair.skull.use`` (the skull's
        fossae fix the plane of a one-stump defect); a mask or mesh input has no CT."""
        case = self.cases[case_id]
        base = f"results/{case_id}"
        inputs = {"original": f"{base}/original.stl"}
        if case.input.kind not in ("mask", "mesh") and case.repair.skull.use:
            inputs["ct"] = f"{base}/ct.nrrd"
        return inputs

    def prosthesis_inputs(self, case_id: str) -> dict[str, str]:
        """The repair model and plane, the original mandible (its stumps, for the cut-face check), and
        the CT when the teeth are found by HU in it."""
        case = self.cases[case_id]
        base = f"results/{case_id}"
        inputs = {"repair": f"{base}/repair.stl", "plane": f"{base}/plane.json", "original": f"{base}/original.stl"}
        if case.input.kind not in ("mask", "mesh") and case.prosthesis.teeth in ("auto", "hu", "plane"):
            inputs["ct"] = f"{base}/ct.nrrd"
        return inputs

    def metrics_inputs(self, case_id: str) -> dict[str, str]:
        base = f"results/{case_id}"
        return {name: f"{base}/{name.replace('_qa', '')}.qa.json"
                for name in ("original_qa", "repair_qa", "prosthesis_qa", "scaffold_qa")} | {
            "plane": f"{base}/plane.json"}

    def report_artefacts(self, case_id: str) -> list[str]:
        """Names of :data:`mandible_scaffold.report.case_report.ARTEFACTS` this case produces."""
        names = ["original", "original_qa"]
        if self.cases[case_id].input.kind != "mesh":   # a mesh input has no mask and no CT
            names += ["mask", "segmentation"]
        if self.cases[case_id].input.kind not in ("mask", "mesh"):
            names.append("ct")
        if self.has_defect(case_id):
            names += ["mirror", "repair", "repair_qa", "plane", "prosthesis", "prosthesis_qa",
                      "scaffold", "scaffold_qa", "scaffold_arrays", "metrics"]
            # the print files, so the report names each with its size and SHA-256
            names += ["print_scaffold", "print_prosthesis", "print_3mf"]
        return names

    def input_files(self, case_id: str) -> list[str]:
        """The case's input data files (for the provenance hash)."""
        return self.ct_source(case_id) or list(self.mask_source(case_id).values())

    def scaffold_mem_mb(self, case_id: str, prosthesis=None) -> int:
        """Memory to ask a cluster for (MB): a base plus the scaffold's estimated triangles, which
        grow with the part's volume, the cells per cm^3 and the triangles per cell.

        ``prosthesis``: the job's prosthesis STL. Snakemake evaluates a resource callable again
        just before the job is scheduled, when that file exists: the part's volume is then read
        from the prosthesis QA record beside it (``prosthesis.qa.json``). Before (``snakemake -n``,
        planning) it is ``tol.SCAFFOLD_MEM_PLANNING_VOLUME_CM3``. A Cartesian cell has
        12 x segments triangles; a TPMS cell's are estimated from its period and chord tolerance
        before it is meshed (``tpms.estimate_cell_triangles``), and its cell is the period.
        """
        lat = self.cases[case_id].lattice
        if lat.kind == "cartesian":
            cell_mm, triangles = lat.spacing_mm, 12 * lat.segments
        else:
            from mandible_scaffold.scaffold.tpms import estimate_cell_triangles

            cell_mm, triangles = lat.tpms.period_mm, estimate_cell_triangles(lat)
        volume_cm3 = _prosthesis_volume_cm3(prosthesis) or tol.SCAFFOLD_MEM_PLANNING_VOLUME_CM3
        # 1/t^3 leaves float range for t under ~1e-100 mm; any t under 1 µm asks for the cap anyway
        cells_per_cm3 = 1000.0 / max(cell_mm, 1e-3) ** 3
        mb = tol.SCAFFOLD_MEM_BASE_MB + volume_cm3 * cells_per_cm3 * triangles * tol.SCAFFOLD_MEM_BYTES_PER_TRIANGLE / 1e6
        return int(min(mb, tol.SCAFFOLD_MEM_MAX_MB))

    def mask_source(self, case_id: str) -> dict[str, str]:
        """Input of the segmentation stage: the imported CT, or a ready mask file."""
        inp = self.cases[case_id].input
        if inp.kind == "mask":
            if not Path(inp.path).is_file():
                raise ConfigError(f"case '{case_id}': input.path = '{inp.path}' not found")
            return {"mask": str(inp.path)}
        return {"ct": f"results/{case_id}/ct.nrrd"}



def _prosthesis_volume_cm3(prosthesis) -> float | None:
    """Volume (cm^3) of the prosthesis from the QA record beside its STL, None when there is none
    yet (the workflow is being planned) or it cannot be read."""
    if not prosthesis:
        return None
    qa = Path(str(prosthesis)).with_suffix(".qa.json")
    try:
        volume = float(json.loads(qa.read_text())["volume_mm3"]) / 1000.0
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return volume if math.isfinite(volume) and volume > 0 else None

def _snakemake_job():
    """The ``snakemake`` object Snakemake injects into a ``script:`` (None outside one)."""
    main = sys.modules.get("__main__")
    return getattr(main, "snakemake", None)


def _job_outputs_and_accept(case_id: str, outputs, accept):
    """Output files and accepted warning codes of the running job, from Snakemake's
    ``snakemake`` object when not given (so the stage scripts need not pass them)."""
    sm = _snakemake_job() if outputs is None or accept is None else None
    if outputs is None:
        outputs = list(sm.output) if sm is not None else []
    if accept is None:
        accept = ()
        if sm is not None:
            try:
                accept = Study.from_snakemake(dict(sm.config))[case_id].accept_warnings
            except (ScaffoldError, KeyError):
                accept = ()
    return [str(o) for o in outputs], tuple(accept)


def tune_allocator() -> bool:
    """Keep the memory of freed large arrays in this process (glibc ``mallopt``) instead of handing
    it back to the system at every ``free``; returns whether it was set (glibc only).

    By default glibc serves each array over 32 MB by a fresh ``mmap`` and unmaps it on free, so
    every big numpy temporary faults in newly zeroed pages: on the 2-core VM of the benchmarks
    that was 3.7 s of system time in the 8 s QA of a fine scaffold (7 M triangles), and the
    scaffold stage as a whole went from 28.7 to 22.3 s with it set, at 11 % more peak memory
    (the heap holds what it freed). The stages are short-lived processes, so what the heap keeps
    is returned when they end. Thresholds: ``tolerances.ALLOC_MMAP_THRESHOLD_BYTES``,
    ``ALLOC_TRIM_THRESHOLD_BYTES``.
    """
    import ctypes

    from mandible_scaffold import tolerances as tol

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version            # glibc, not musl: mallopt's parameters differ
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(libc.mallopt(m_mmap_threshold, ctypes.c_int(tol.ALLOC_MMAP_THRESHOLD_BYTES)) == 1
                and libc.mallopt(m_trim_threshold, ctypes.c_int(tol.ALLOC_TRIM_THRESHOLD_BYTES)) == 1)


def _job_mem_mb() -> float | None:
    """``resources.mem_mb`` of the running Snakemake job (None outside one or when not set)."""
    sm = _snakemake_job()
    try:
        value = sm.resources.get("mem_mb") if sm is not None else None
        return float(value) if value is not None else None
    except (AttributeError, TypeError, ValueError):
        return None


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (``ru_maxrss``), MB (10^6 bytes)."""
    import resource

    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb * (1 if sys.platform == "darwin" else 1024) / 1e6


@contextlib.contextmanager
def stage_logging(log_path: str | Path, stage: str, case_id: str, outputs=None, accept=None):
    """Send logging and warnings of one stage to its Snakemake log file.

    When the stage succeeds, the warnings it wrote into its JSON ``outputs`` go to the console
    (once, with case and stage) and the log, and a serious one the case does not ``accept``
    (``accept_warnings`` codes, or a per-setting policy) fails the stage
    (:func:`mandible_scaffold.checks.report_stage`). Under Snakemake, ``outputs`` and ``accept``
    default to the job's outputs and the case's ``accept_warnings``.

    On an error the message (and, for unexpected errors, the traceback) is written to
    the log and to stderr, then re-raised so Snakemake marks the job failed and
    removes its outputs.
    """
    from mandible_scaffold.checks import report_stage
    from mandible_scaffold.outputs import honour_umask
    from mandible_scaffold.report.provenance import memory_overrun_warning, separate_run_metadata

    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(log_path, mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    logging.captureWarnings(True)
    log = logging.getLogger(f"mandible_scaffold.{stage}")
    start = time.perf_counter()
    log.info("case %s: stage %s started%s", case_id, stage,
             " (freed memory kept in the process heap)" if tune_allocator() else "")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            yield log
        files, accepted = _job_outputs_and_accept(case_id, outputs, accept)
        json_files = [f for f in files if f.endswith(".json") and Path(f).name != "provenance.json"]
        # wall-clock times and the like go to logs/, so results repeat byte for byte
        run_json = log_path.with_name(f"{stage}.run.json")
        separate_run_metadata(json_files, run_json)
        honour_umask(files + [str(run_json)])  # atomic writes make 0600 files; results and logs follow the umask
        report_stage(case_id, stage, json_files, accepted)
    except ScaffoldError as exc:
        log.error("%s", exc)
        print(f"[{case_id}/{stage}] ERROR: {exc}", file=sys.stderr)
        raise
    except Exception:
        log.error("unexpected failure:\n%s", traceback.format_exc())
        raise
    else:
        # the process's true peak (Snakemake's benchmark max_rss samples and can miss a short one)
        # and the job's memory limit; read back by stage_log_memory
        peak, limit = peak_rss_mb(), _job_mem_mb()
        log.info("case %s: stage %s done in %.2f s, peak memory %.0f MB%s", case_id, stage,
                 time.perf_counter() - start, peak, "" if limit is None else f" of mem_mb {limit:.0f}")
        over = memory_overrun_warning(stage, peak, limit)
        if over is not None:
            from mandible_scaffold.checks import console_line

            line = console_line(case_id, over)
            print(line, file=sys.stderr)
            log.warning("%s", line)
    finally:
        root.removeHandler(handler)
        handler.close()

