# Paper step 1a: read the CT (DICOM, NIfTI/NRRD, raw) into an HU volume in LPS.


rule import_ct:
    input:
        source=lambda w: STUDY.ct_source(w.case),
    output:
        volume="results/{case}/ct.nrrd",
        report="results/{case}/ct.json",
    params:
        settings=lambda w: STUDY.section(w.case, "input"),
        code=code_hash("import_ct"),
    log:
        "logs/{case}/import_ct.log",
    benchmark:
        "logs/{case}/import_ct.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=3000,
        runtime=10,
    script:
        "../scripts/import_ct.py"
