# Built-in sample CT: a synthetic head written as a real DICOM series, with ground truth.


rule phantom:
    output:
        directory("results/{case}/phantom"),
    params:
        settings=lambda w: STUDY.section(w.case, "input.phantom"),
        code=code_hash("phantom"),
    log:
        "logs/{case}/phantom.log",
    benchmark:
        "logs/{case}/phantom.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=3000,
        runtime=10,
    script:
        "../scripts/phantom.py"
