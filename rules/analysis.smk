# Paper step 5: porosity and printability (metrics.json), and SLS print files.


rule metrics:
    input:
        unpack(lambda w: STUDY.metrics_inputs(w.case)),
        scaffold_mesh="results/{case}/scaffold.stl",
        prosthesis_mesh="results/{case}/prosthesis.stl",
    output:
        metrics="results/{case}/metrics.json",
    params:
        lattice=lambda w: STUDY.section(w.case, "lattice"),
        fabrication=lambda w: STUDY.section(w.case, "fabrication"),
        code=code_hash("metrics"),
    log:
        "logs/{case}/metrics.log",
    benchmark:
        "logs/{case}/metrics.benchmark.tsv"
    threads: 2
    resources:
        mem_mb=3000,
        runtime=5,
    script:
        "../scripts/metrics.py"


rule export:
    input:
        scaffold="results/{case}/scaffold.stl",
        scaffold_arrays="results/{case}/scaffold.mesh.npz",
        scaffold_qa="results/{case}/scaffold.qa.json",
        prosthesis="results/{case}/prosthesis.stl",
    output:
        scaffold_stl="results/{case}/print/{case}_scaffold.stl",
        prosthesis_stl="results/{case}/print/{case}_prosthesis.stl",
        three_mf="results/{case}/scaffold.3mf",
    params:
        code=code_hash("export"),
    log:
        "logs/{case}/export.log",
    benchmark:
        "logs/{case}/export.benchmark.tsv"
    threads: 2  # the 3MF is deflated in a second thread while its text is formatted
    resources:
        mem_mb=3000,
        runtime=10,
    script:
        "../scripts/export.py"
