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
