# Paper step 1b: bone mask, mandible isolation, marching cubes -> original.stl.


rule segment:
    input:
        unpack(lambda w: STUDY.mask_source(w.case)),
    output:
        mask="results/{case}/mandible_mask.nrrd",
        report="results/{case}/segmentation.json",
    params:
        source=lambda w: STUDY.segment_source(w.case),
        settings=lambda w: STUDY.section(w.case, "segmentation", exclude=("surface",)),
        defect=lambda w: STUDY.section(w.case, "defect") if STUDY.cases[w.case].defect else None,
        code=code_hash("segment"),
    log:
        "logs/{case}/segment.log",
    benchmark:
        "logs/{case}/segment.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=15,
    script:
        "../scripts/segment.py"


rule reconstruct:
    input:
        mask="results/{case}/mandible_mask.nrrd",
    output:
        mesh="results/{case}/original.stl",
        qa="results/{case}/original.qa.json",
    params:
        settings=lambda w: STUDY.section(w.case, "segmentation.surface"),
        max_shells=lambda w: STUDY.max_pieces(w.case),
        code=code_hash("reconstruct"),
    log:
        "logs/{case}/reconstruct.log",
    benchmark:
        "logs/{case}/reconstruct.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=3000,
        runtime=10,
    script:
        "../scripts/reconstruct.py"
