# Default run of `snakemake --cores 2`: the built-in sample case.
# A study file has this shape: shared `defaults`, then `cases` as case files, inline cases,
# or `{from: <case.yaml>, ...overrides}`. Relative paths are relative to the project root.
cases:
  - config/cases/phantom_left.yaml
