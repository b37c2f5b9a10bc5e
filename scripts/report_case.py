"""Snakemake adapter: rule report_case -> provenance.json, then report.write_case_report."""
from pathlib import Path

from mandible_scaffold.provenance import benchmark_files, write_provenance
from mandible_scaffold.report import ARTEFACTS, write_case_report
from mandible_scaffold.workflow import stage_logging

sm = snakemake  # noqa: F821 (injected by Snakemake)
with stage_logging(sm.log[0], "report_case", sm.wildcards.case):
    record = write_provenance(sm.output.provenance, sm.params.case_config, list(sm.input.source),
                              benchmark_files(sm.params.benchmarks), case_id=sm.wildcards.case)
    artefacts = {name: sm.input[name] for name in ARTEFACTS if name in sm.input.keys()}
    write_case_report(sm.wildcards.case, artefacts, Path(sm.output.html).parent, provenance=record)
