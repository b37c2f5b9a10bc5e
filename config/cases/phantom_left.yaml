# Built-in sample case: synthetic adult head CT (DICOM series written by the workflow),
# a 40 mm segment of the left mandibular body removed as by a tumour resection.
case:
  id: phantom_left
  description: Synthetic head CT, 40 mm left body defect (paper Fig. 3, Position 1).
input:
  kind: phantom
  phantom:
    seed: 1
    defect:
      side: left
      length_mm: 40
# The resection planes as a surgeon would plan them (LPS mm): a point on the bone where each
# cut runs, and the cut's normal. They match the phantom's ground truth (truth/truth.json);
# tests/test_sample_cases.py checks that they do.
defect:
  side: left
  planes:
    - point: [14.283879, -42.088725, -26.0]
      normal: [0.854484, 0.519478, 0.0]
    - point: [34.950275, -8.782902, -22.583333]
      normal: [-0.299048, -0.954238, 0.0]
repair:
  method: auto
lattice:
  radius_mm: 1.0
  spacing_mm: 3.0
  segments: 32
fabrication:
  # The paper's weighed SLS prints (its sample), to show the physical porosity path.
  mass_prosthesis_g: 11.9
  mass_scaffold_g: 4.5
  # ... printed with the paper's lattice: the masses stand only for this design.
  printed_with: {radius_mm: 1.0, spacing_mm: 3.0, segments: 32}
