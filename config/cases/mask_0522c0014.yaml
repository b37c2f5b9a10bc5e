# A real clinical mandible segmentation as the entry point (no CT): TCIA head-and-neck
# segmentation set of Nikolov et al. (arXiv:1809.04430; JMIR 2021), CTs from TCIA (Head-Neck
# Cetuximab, TCGA-HNSC), licence CC BY 4.0. Read from ../shared/data (not in this repository).
case:
  id: mask_0522c0014
  description: Oncologist's mandible mask of case 0522c0014; reconstruction only.
input:
  kind: mask
  path: ../shared/data/mandible_masks/validation_oncologist_0522c0014.nrrd
