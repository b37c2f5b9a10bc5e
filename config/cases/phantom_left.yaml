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
