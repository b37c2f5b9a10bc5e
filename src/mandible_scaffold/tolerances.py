"""Numerical tolerances and thresholds, kept in one place.

Lengths are millimetres, volumes cubic millimetres, angles degrees.
"""

#: Slice spacing above this triggers the paper's precision warning (§3.1).
MAX_RECOMMENDED_SLICE_SPACING_MM = 1.0

#: Relative spread of slice spacings below which a series counts as regular.
SLICE_SPACING_REL_TOL = 0.01

#: Absolute slice spacing difference (mm) below which a series counts as regular.
SLICE_SPACING_ABS_TOL_MM = 0.01

#: Angle (deg) between the slice normal and the stacking direction above which
#: the series is treated as gantry-tilted.
GANTRY_TILT_TOL_DEG = 0.1

#: Default HU window of the paper for bone.
BONE_HU_MIN = 516.0
BONE_HU_MAX = 3071.0

#: Relative volume tolerance used when comparing a mesh to its voxel mask.
MESH_VOLUME_REL_TOL = 0.02

#: In-plane offset between consecutive slice origins, as a fraction of a pixel, above
#: which the slices are shifted in-plane onto a common orthogonal grid (gantry tilt).
SLICE_INPLANE_OFFSET_TOL_PX = 0.1

#: Largest difference between the ImageOrientationPatient direction cosines of two
#: slices (and largest |row . column|) still counted as the same orthogonal orientation.
ORIENTATION_TOL = 1e-4

#: Relative difference of PixelSpacing between slices still counted as equal.
PIXEL_SPACING_REL_TOL = 1e-4

#: HU written where a resampled (tilt-corrected) grid has no scanned data: air.
OUTSIDE_SCAN_HU = -1024.0

#: |cos| between two axes of a volume's affine above which it counts as non-orthogonal.
AFFINE_ORTHOGONALITY_TOL = 1e-3
