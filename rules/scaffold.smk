# Paper step 4: Cartesian lattice negative, subtracted from the prosthesis -> scaffold.stl.
# negative.npz holds the negative as its cells (exact, small); lattice.negative 'mesh' (or 'auto' on
# coarse lattices) also writes negative.stl beside it, which nothing downstream reads. scaffold.mesh.npz:
# the scaffold's indexed mesh (the STL's vertices and faces), so export and report need not weld it again.


rule scaffold:
    input:
        prosthesis="results/{case}/prosthesis.stl",
    output:
        negative="results/{case}/negative.npz",
        scaffold="results/{case}/scaffold.stl",
        arrays="results/{case}/scaffold.mesh.npz",
        qa="results/{case}/scaffold.qa.json",
    params:
        settings=lambda w: STUDY.section(w.case, "lattice"),
        code=code_hash("scaffold"),
    log:
        "logs/{case}/scaffold.log",
    benchmark:
        "logs/{case}/scaffold.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=lambda w, input: STUDY.scaffold_mem_mb(w.case, input.prosthesis),
        runtime=60,
    script:
        "../scripts/scaffold.py"
