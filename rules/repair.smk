# Paper step 2: mid-sagittal plane, mirror substitution or hole filling -> repair.stl.


rule repair:
    input:
        unpack(lambda w: STUDY.repair_inputs(w.case)),
    output:
        repair="results/{case}/repair.stl",
        mirror="results/{case}/mirror.stl",
        plane="results/{case}/plane.json",
        qa="results/{case}/repair.qa.json",
    params:
        defect=lambda w: STUDY.section(w.case, "defect"),
        settings=lambda w: STUDY.section(w.case, "repair"),
        code=code_hash("repair"),
    log:
        "logs/{case}/repair.log",
    benchmark:
        "logs/{case}/repair.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    script:
        "../scripts/repair.py"
