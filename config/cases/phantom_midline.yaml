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
