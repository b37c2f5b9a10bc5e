# A three-case study on reduced grids (same anatomy and defects as the sample cases, 1.25 mm
# pixels, 1.6 mm slices): the SLURM demonstration (benchmarks/slurm_local.sh) and quick studies.
# `defaults` are merged under every case; a case's own keys win.
defaults:
  input:
    phantom: {shape: [160, 160, 70], pixel_spacing_mm: 1.25, slice_spacing_mm: 1.6}
cases:
  - from: config/cases/phantom_left.yaml
    case: {id: study_left}
  - from: config/cases/phantom_left.yaml
    case: {id: study_left_fine_lattice}
    input: {phantom: {seed: 5}}
    lattice: {radius_mm: 0.6, spacing_mm: 2.0, segments: 16}
    fabrication: {mass_prosthesis_g: null, mass_scaffold_g: null}   # the weighed prints were of r 1, t 3
  - from: config/cases/phantom_midline.yaml
    case: {id: study_midline}
