# Built-in sample case: synthetic adult head CT with a 40 mm segment across the symphysis
# removed (paper Fig. 3, Position 3: mirroring alone cannot cover it).
case:
  id: phantom_midline
  description: Synthetic head CT, 40 mm defect across the midline (Position 3).
input:
  kind: phantom
  phantom:
    seed: 2
    defect:
      side: midline
      length_mm: 40
# Resection planes (LPS mm) matching the phantom's ground truth (tests/test_sample_cases.py).
defect:
  side: midline
  planes:
    - point: [-18.306309, -39.129555, -25.333333]
      normal: [0.751203, -0.660071, 0.0]
    - point: [18.306309, -39.129555, -25.333333]
      normal: [-0.751203, -0.660071, 0.0]
repair:
  method: auto
lattice:
  radius_mm: 1.0
  spacing_mm: 3.0
  segments: 32
