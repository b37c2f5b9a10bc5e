# Paper step 3: cut the regeneration part out of the repair model, solid, teeth removed.


rule prosthesis:
    input:
        unpack(lambda w: STUDY.prosthesis_inputs(w.case)),
    output:
        mesh="results/{case}/prosthesis.stl",
        qa="results/{case}/prosthesis.qa.json",
    params:
        defect=lambda w: STUDY.section(w.case, "defect"),
        settings=lambda w: STUDY.section(w.case, "prosthesis"),
        code=code_hash("prosthesis"),
    log:
        "logs/{case}/prosthesis.log",
    benchmark:
        "logs/{case}/prosthesis.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    script:
        "../scripts/prosthesis.py"
