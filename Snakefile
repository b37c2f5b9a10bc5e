# mandible-scaffold: CT scan -> printable porous mandible scaffold.
# Run the built-in sample case:   snakemake --cores 2
# Run a case or a study:          snakemake --configfile config/cases/phantom_left.yaml --cores 2
from mandible_scaffold.workflow import Study, WILDCARD_CASE, code_hash

STUDY = Study.from_snakemake(config)

wildcard_constraints:
    case=WILDCARD_CASE,


include: "rules/phantom.smk"
include: "rules/ct.smk"
include: "rules/reconstruct.smk"


rule all:
    input:
        expand("results/{case}/original.stl", case=STUDY.ids),
        expand("results/{case}/original.qa.json", case=STUDY.ids),
