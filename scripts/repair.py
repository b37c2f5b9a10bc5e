"""Snakemake adapter: rule repair -> pipeline.run_repair."""
from mandible_scaffold.config import DefectSettings, RepairSettings
from mandible_scaffold.workflow.pipeline import run_repair
from mandible_scaffold.workflow.snakemake_glue import stage_logging

sm = snakemake  # noqa: F821 (injected by Snakemake)
with stage_logging(sm.log[0], "repair", sm.wildcards.case):
    run_repair(DefectSettings.model_validate(sm.params.defect), RepairSettings.model_validate(sm.params.settings),
               sm.input.original, sm.output.repair, sm.output.mirror, sm.output.plane, sm.output.qa,
               ct_path=sm.input.get("ct"))
