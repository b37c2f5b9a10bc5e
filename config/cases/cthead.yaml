# Real cadaver head CT: University of North Carolina (SoftLab, "Chapel Hill Volume Rendering Test
# Data Set, Vol. II"), North Carolina Memorial Hospital, and the Stanford volume data archive.
# Free to redistribute with full acknowledgement of the source (keep this acknowledgement).
#
# Not in this repository. Unpack it beside the project (next to ../shared), then run
#   tar xzf ../shared/data/cthead/cthead_stanford_unc_113slices.tar.gz -C ..
#   snakemake --configfile config/cases/cthead.yaml --cores 2
case:
  id: cthead
  description: UNC/Stanford CThead, 113 raw slices; reconstruction of the intact mandible.
input:
  kind: raw
  path: ../cthead/CThead.*
  shape: [256, 256, 113]
  dtype: ">i2"
  # ASSUMPTION: the voxel size is not documented, only its aspect 1:1:2; we take 1 x 1 x 2 mm.
  spacing_mm: [1.0, 1.0, 2.0]
  spacing_note: "assumed 1 x 1 x 2 mm: the source documents only the aspect ratio 1:1:2"
  # Rows run anterior to posterior, slice 1 is the top of the head (slices run inferior); the
  # columns are taken to run to the patient's left (radiological convention; anatomy cannot tell).
  orientation: LPI
  # Uncalibrated values: air about 0, so HU = value - 1024.
  hu_offset: -1024
