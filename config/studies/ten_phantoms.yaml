# Ten-case study on reduced grids (1.25 mm pixels, 1.6 mm slices): left, right and midline
# defects, head poses and lattices vary. Used for the study-scale figures (wall time, memory).
defaults:
  input:
    phantom: {shape: [160, 160, 70], pixel_spacing_mm: 1.25, slice_spacing_mm: 1.6}
# Weighed print masses (inherited from phantom_left.yaml) belong to its r 1, t 3 lattice: other
# lattices drop them.
cases:
  - {from: config/cases/phantom_left.yaml, case: {id: ten_left_a}}
  - {from: config/cases/phantom_left.yaml, case: {id: ten_left_b}, input: {phantom: {seed: 11}}}
  - {from: config/cases/phantom_left.yaml, case: {id: ten_left_r08}, lattice: {radius_mm: 0.8}, fabrication: {mass_prosthesis_g: null, mass_scaffold_g: null}}
  - {from: config/cases/phantom_left.yaml, case: {id: ten_left_t25}, lattice: {radius_mm: 0.8, spacing_mm: 2.5}, fabrication: {mass_prosthesis_g: null, mass_scaffold_g: null}}
  - {from: config/cases/phantom_left.yaml, case: {id: ten_left_n16}, lattice: {segments: 16}, fabrication: {mass_prosthesis_g: null, mass_scaffold_g: null}}
  - case: {id: ten_right}
    input: {kind: phantom, phantom: {seed: 13, defect: {side: right, length_mm: 40}}}
    defect:
      side: right
      planes:
        - {point: [-14.283879, -42.088725, -26.0], normal: [-0.854484, 0.519478, 0.0]}
        - {point: [-34.950275, -8.782902, -22.583333], normal: [0.299048, -0.954238, 0.0]}
  - {from: config/cases/phantom_left.yaml, case: {id: ten_left_plane}, prosthesis: {teeth: plane}}
  - {from: config/cases/phantom_midline.yaml, case: {id: ten_midline_a}}
  - {from: config/cases/phantom_midline.yaml, case: {id: ten_midline_b}, input: {phantom: {seed: 12}}}
  - {from: config/cases/phantom_midline.yaml, case: {id: ten_midline_r08}, lattice: {radius_mm: 0.8}, fabrication: {mass_prosthesis_g: null, mass_scaffold_g: null}}
