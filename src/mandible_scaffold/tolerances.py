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
#: The HU check (ctio.hu_sanity) takes values above this as off the HU scale of tissue and bone
#: (metal on an extended scale reaches ~30,000 HU), and calls the values implausible only when more
#: than this share of the volume is off scale: dental metal fills 0.002-0.007 % of the OpenKBP CTs
#: with an extended range; a byte-swapped int16 CT puts most voxels off scale.
HU_OFF_SCALE_ABOVE = 4000.0
HU_OFF_SCALE_MAX_FRACTION = 0.01

#: Relative volume tolerance used when comparing a mesh to its voxel mask.
MESH_VOLUME_REL_TOL = 0.02

#: Self-intersection (meshqa.self_intersecting_faces): two faces cross when each reaches more
#: than this far (mm) to both sides of the other's plane and their intersection segments overlap
#: by more than it. Shallower contacts are rounding: pymeshlab's face-face test flags the
#: coplanar triangles of a flat cap in a tilted frame (27-88 faces of a 96-gon prism's two caps)
#: and ε-touching Boolean slivers; 1 µm is 30 times manifold3d's own tolerance on a mandible
#: (3.4e-5 mm) and far below a printer's resolution.
SELF_INTERSECTION_DEPTH_MM = 1e-3
#: A Boolean's result is simplified (manifold3d ``simplify``) at this tolerance (mm) before it is
#: written: edges it collapses move the surface by less, and vertices closer than float32
#: resolution (6e-5 mm at 500-1000 mm from the origin), which a binary STL would weld into a
#: non-manifold edge, are merged first. Vertices still at one float32 position after that are moved
#: this far apart (meshqa.separate_float32_coincident).
BOOLEAN_SIMPLIFY_MM = 1e-4
#: ... repeated for the vertices still shared, at most this many times (a cluster's members can move
#: to one position together).
FLOAT32_SEPARATION_ROUNDS = 4
#: Shells of a Boolean's result below this volume (mm³; a 0.1 mm cube) are dust where a cut plane
#: grazes the surface, not pieces of bone: counted apart, never as cavities or fragments.
BOOLEAN_DUST_MM3 = 1e-3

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

# --------------------------------------------------------------------------- mandible isolation
# Anatomical plausibility ranges of an adult (or adolescent) mandible, used to recognise the
# mandible among the bone components of a head CT. Deliberately wide: they reject the skull,
# spine, hyoid and maxilla, not unusual mandibles.

#: Left-right extent (condyle to condyle, outer), mm.
MANDIBLE_WIDTH_MM = (70.0, 130.0)
#: Antero-posterior extent (chin to condyle / gonion), mm.
MANDIBLE_DEPTH_MM = (45.0, 130.0)
#: Supero-inferior extent (condyle or coronoid to the lower border of the chin), mm.
MANDIBLE_HEIGHT_MM = (30.0, 120.0)
#: Bone volume of the mask (cortical shell with or without filled cancellous bone), mm^3.
MANDIBLE_VOLUME_MM3 = (10_000.0, 200_000.0)

#: Voxel size (mm) of the coarse grid on which the erosion search runs for fine scans.
SEPARATION_GRID_MM = 0.8
#: Step (mm) of the progressive erosion.
SEPARATION_STEP_MM = 0.25
#: Eroded fragments below this volume (mm^3) are not watershed markers of their own: they are
#: flooded from the neighbour with the widest bone connection (teeth, coronoid tips).
SEPARATION_MARKER_MIN_MM3 = 300.0
#: After the watershed, regions below this fraction of the mandible's volume that touch it are
#: merged into the neighbour they share the largest contact with (loose teeth, fragments).
SEPARATION_MERGE_FRACTION = 0.1

#: Radius (mm) of the in-plane opening in metal-artefact slices: thinner structures are
#: streak candidates.
STREAK_HALF_WIDTH_MM = 2.5
#: Voxels saturated at the scanner maximum count as metal when at least this many share the
#: maximum value (a clipping plateau) and it lies this far above hu_min.
CLIP_PLATEAU_MIN_VOXELS = 50
CLIP_PLATEAU_MIN_ABOVE_BONE_HU = 1000.0

#: Mesh shells with fewer faces than this are dropped as degenerate debris.
MESH_MIN_SHELL_FACES = 20

# --------------------------------------------------------------------------- repair model (§3.2)

#: Defect envelope: stump cross-sections swept between the resection points, scaled about their
#: centroid by this factor and grown by this margin (mm); see ``config.DefectSettings``.
DEFECT_ENVELOPE_SCALE = 1.5
DEFECT_ENVELOPE_MARGIN_MM = 6.0

#: A resection plane's point must lie within this distance (mm) of the bone section it cuts.
DEFECT_MAX_POINT_DISTANCE_MM = 10.0

#: A defect region holding more than this fraction of the mandible volume is refused.
DEFECT_MAX_VOLUME_FRACTION = 0.6

#: Shortest distance (mm) between the two resection points.
DEFECT_MIN_LENGTH_MM = 5.0

#: Offset (mm) into the stump at which stump cross-sections are taken.
DEFECT_SECTION_OFFSET_MM = 1.0

#: Two resection planes may cross no more than this share of each other's cut face (the section
#: of bone on the plane): beyond it the cuts meet inside the bone and bound no segment. Above
#: zero so that planes meeting at the rim of a face (an oblique cut grazing the cortex) pass.
DEFECT_CUT_CROSSING_SHARE = 0.10

#: A region reaching less than this (mm) across the mid-sagittal plane still counts as one-sided.
MIDLINE_TOLERANCE_MM = 1.0

#: Symmetry registration: fewer inliers than this fraction is a failed plane.
SYMMETRY_MIN_INLIER_FRACTION = 0.6

# --------------------------------------------------------------------------- lattice scaffold (§4)

#: Default triangle budget of a lattice negative or scaffold (about 5 GB of mesh in memory).
LATTICE_MAX_TRIANGLES = 30_000_000
#: Margin, as a fraction of the spacing t, by which a lattice cell box is grown when testing it
#: against the prosthesis surface: cells this close to the surface go through the Boolean, so no
#: cell wall of the tiled negative comes near the prosthesis surface (no coplanar contacts).
LATTICE_CELL_MARGIN_REL = 0.05
#: A TPMS scaffold's surface-cell Boolean is split in two halves run on two threads at the plane
#: through this fraction of a column of cells (from its lower wall) along the longest axis: off the
#: column's walls, its node (0.5) and the cell's symmetry planes, so the plane meets no tiled
#: vertex, wall or cap; the column's cells go into both halves.
LATTICE_BOOLEAN_SPLIT_AT = 0.2718
#: ... when the surface cells span at least this many columns along that axis (else one Boolean).
LATTICE_BOOLEAN_SPLIT_MIN_COLUMNS = 4
#: Vertices of the two halves' cut within this distance (mm) of each other are the same vertex,
#: computed a few ulps apart by the two Booleans (seen: 3.6e-15 mm); a rim vertex of one half
#: within it of a rim edge of the other lies on that edge (a T-junction the join splits).
LATTICE_BOOLEAN_SPLIT_WELD_MM = 1e-9
#: Meshes with at most this many triangles are also checked with trimesh ``is_volume`` and a
#: manifold3d round trip; larger ones with the equivalent vectorised edge-pairing test only.
LATTICE_FULL_CHECK_MAX_TRIANGLES = 3_000_000
#: With lattice.negative 'auto', negatives up to this many triangles are also written as an STL (the
#: paper's r 1, t 3 lattice: ~0.35 M triangles, 17 MB); a fine lattice's (10^7 triangles, 600 MB of
#: STL that nothing downstream reads) is kept as its cells only.
LATTICE_NEGATIVE_MESH_MAX_TRIANGLES = 2_000_000
#: Fraction of the surface cells' channel triangles that end up in the scaffold (the prosthesis
#: surface cuts the cells it crosses about in half); for the triangle and memory estimates.
LATTICE_SURFACE_CELL_INSIDE = 0.5
#: Peak memory model of the scaffold stage (lattice.estimate_memory): the interpreter with numpy,
#: scipy, trimesh and manifold3d loaded (MB), bytes per triangle of the surface-cell negative in the
#: Boolean phase, per scaffold triangle in the assembly and QA phase, and per triangle of a full
#: mesh negative. Set from benchmarks/bench_stages.py --memory-only on 8 cases (the sample
#: prosthesis and lattice.bone_like_solid at r/t/n 1/3/32, 0.25/1.0/16, 0.25/0.8/16, 0.2/0.6/16:
#: peaks 0.26-2.4 GB). The stages keep freed memory in their heap (ALLOC_* below), which raised
#: the assembly/QA phase's peak (per scaffold triangle 330 -> 380 bytes); the estimate is then
#: 0.75-1.28x the measured peak (ru_maxrss) on all of them.
LATTICE_MEM_BASE_MB = 200.0
LATTICE_MEM_BOOLEAN_BYTES = 560.0
LATTICE_MEM_SCAFFOLD_BYTES = 380.0
LATTICE_MEM_NEGATIVE_BYTES = 120.0

#: glibc allocator of the stage processes (workflow.tune_allocator): arrays up to this size come
#: from the heap rather than a fresh mmap (the largest value mallopt takes, 2^31 - 1 bytes), and
#: the heap keeps up to this much freed memory at its top instead of trimming it.
ALLOC_MMAP_THRESHOLD_BYTES = 2**31 - 1
ALLOC_TRIM_THRESHOLD_BYTES = 2**31 - 1
#: A stage over its job's resources.mem_mb is told to ask for this much more than its peak (the
#: peak of the same stage varies between runs: heap reuse, Snakemake's sampling, other inputs).
MEM_MB_SUGGEST_FACTOR = 1.25
#: Mesh QA runs manifold3d's own check (about 2 µs per triangle) on meshes up to this many
#: triangles; bigger ones (fine-lattice scaffolds) rest on the equivalent edge-pairing and
#: vertex-fan checks of meshqa.mesh_qa_arrays.
QA_MANIFOLD3D_MAX_FACES = 3_000_000
#: Relative tolerance on the volume when comparing a tiled negative with a Boolean union.
LATTICE_VOLUME_REL_TOL = 1e-6
#: A closed void in the scaffold thinner than this on average (3 |volume| / area, mm) is a sliver left
#: where a channel grazes the prosthesis' surface, filled; a lattice pore is as thick as 1.5 x the
#: channel radius (0.15 mm at r = 0.1 mm), and no printer resolves 10 µm. Seen: two voids of 5e-5 and
#: 7e-5 mm^3, 4-6 µm thick, on the mesh sample case on one machine and not on another (same packages).
LATTICE_SLIVER_THICKNESS_MM = 0.01

# --------------------------------------------------------------------------- TPMS lattices (#30)
#: Default chord tolerance of a TPMS unit cell, as a fraction of the period: the largest distance
#: (first order, |g - c| / |grad g|) of a sampled point of any cell triangle from the implicit
#: surface. 0.006 x 3 mm = 18 um, below a 0.45 mm voxel marching-cubes gyroid (measured in
#: benchmarks/bench_tpms.py) and far below an SLS beam (0.4 mm).
TPMS_CHORD_TOL_REL = 0.006
#: ... but the default is never finer than this, mm: 0.006 x period would ask 6 um of a 1 mm
#: period, a twentieth of what a powder-bed printer resolves (SLS and SLM: 50-100 um layers, 70-400
#: um spots; this project's beam is 0.4 mm). 20 um is a fifth of the 0.1 mm layer and still a
#: sixth of the ~0.13 mm sheet of a 1 mm, 60 % sheet gyroid. Triangles per cell scale about as
#: 1/tolerance (1 mm sheet gyroid, decimated: 1,380 triangles at 10 um, 772 at 20 um).
TPMS_CHORD_TOL_MIN_MM = 0.02
#: Decimation of the unit cell (tpms.decimate_cell): a collapse or flip is refused when a changed
#: triangle's normal turns more than this from its old normal or from the implicit surface's.
TPMS_DECIMATE_MAX_TURN_DEG = 60.0
#: The level set a decimated cell starts from meets this share of the chord tolerance (the coarsest
#: such grid of TPMS_CELL_DIVISIONS; the finest grid within the tolerance when none does). 1.0: the
#: coarsest grid within the tolerance (before). Measured, skeletal gyroid 3 mm, 50.8 %, decimated to
#: 14 um: 12 grid steps 1,238 core triangles and a median ten-point error of 4.33 um, 20 steps 1,236
#: and 3.72 um, 24-32 steps 1,220-1,266 and 3.83-3.92 um (docs/tpms.md).
TPMS_LEVEL_SET_TOL_FRACTION = 1.0 / 3.0
#: At most this many rounds of flips and independent collapses (each round removes roughly a
#: sixth of what is left; seen: 15-25 rounds to a standstill).
TPMS_DECIMATE_MAX_ROUNDS = 100
#: Grid divisions per period tried for the unit cell (level set), smallest first; the first whose
#: cell meets the chord tolerance is used. Below 8 the thin sheets of 70 % porosity are lost.
TPMS_CELL_DIVISIONS = (8, 9, 10, 11, 12, 13, 14, 16, 18, 20, 24, 28, 32)
#: Triangles of one unit cell before it is meshed (tpms.estimate_cell_triangles, for the scaffold
#: rule's resources.mem_mb): about K x period / chord tolerance, since a triangle within a chord
#: error e of a surface curved as 1/a covers about e x a. K of the decimated cell by kind and form:
#: the larger of the two measured by `bench_tpms.py --cells` (periods 3 and 1 mm at 20 um, 60 %, level
#: set at TPMS_LEVEL_SET_TOL_FRACTION of the tolerance: gyroid sheet 13.4/16.1, skeletal 7.0/8.6,
#: Schwarz P 7.2/8.2 and 4.0/5.1, diamond 19.8/22.8 and 10.1/12.3), rounded up. The level set (not
#: decimated; graded lattices): K 12.5-47.4 over the twelve cells, and at least the coarsest grid's
#: 7,104 (diamond sheet at 8 steps).
TPMS_MEM_CELL_TRIANGLES_K_DECIMATED = {("gyroid", "sheet"): 17.0, ("gyroid", "skeletal"): 9.0,
                                       ("schwarz_p", "sheet"): 9.0, ("schwarz_p", "skeletal"): 6.0,
                                       ("diamond", "sheet"): 24.0, ("diamond", "skeletal"): 13.0}
TPMS_MEM_CELL_TRIANGLES_K_LEVEL_SET = 48.0
TPMS_MEM_CELL_TRIANGLES_MIN_LEVEL_SET = 7_200
#: The isovalue solved for a target porosity is refined until the meshed cell's exact porosity is
#: this close (fraction) to the target.
TPMS_POROSITY_SOLVE_TOL = 0.001
#: Samples per axis of the quadrature that gives the isovalue's first guess (quantile of g).
TPMS_QUADRATURE_SAMPLES = 96
#: Two wall vertices of a cell this close (fraction of the period) after a period's shift are the
#: same periodic vertex (they differ by the sine's rounding, 1e-15 mm measured).
TPMS_PERIODIC_MATCH_REL = 1e-9
#: Porosities at which a graded TPMS solves the unit cell's isovalue (evenly over its porosity
#: range); the isovalue between them is interpolated linearly along the smooth relation.
TPMS_GRADING_NODES = 6
#: Bins of the porosity map of a graded scaffold (distance from the cut faces, 0..ramp_mm, and
#: one bin beyond it).
TPMS_MAP_BINS = 8
#: Triangles of a level-set pore phase per grid point of its box (for the estimate before meshing;
#: a 60 % sheet gyroid at 13 divisions per period: 0.35).
TPMS_GRADED_TRIANGLES_PER_POINT = 0.4
#: Triangles of a graded level set on which its chord error is measured (fixed seed; all of them
#: when fewer): ten points each, the graded field and its numerical gradient at every point.
TPMS_GRADED_ERROR_SAMPLE = 200_000
#: A band of a graded scaffold's porosity map whose mesh porosity is further than this (fraction)
#: from the design's gets a warning in metrics.json (bands are a few cells thick: partial cells).
TPMS_MAP_MAX_DIFF = 0.05
#: Porosity (fraction) and pore size (mm) ranges recommended for bone scaffolds (paper §4.2).
POROSITY_RANGE = (0.50, 0.90)
PORE_SIZE_RANGE_MM = (0.100, 0.500)
#: Thin structures in metal slices are kept as bone where the bone interpolated through the
#: artefact slab from its two bounding slices lies within this distance (mm).
STREAK_SUPPORT_MM = 3.0
#: Enclosed in-plane (axial) holes up to this area (mm^2) in the bone mask are cancellous bone
#: inside a cortical ring and are filled (with fill_cavities) before the mandible is separated.
#: Larger enclosed regions (the temporal fossa inside the zygomatic arch) are not bone.
CANCELLOUS_HOLE_MAX_MM2 = 300.0
#: The posterior part of a mandible (rami) rises at least this far (mm) above its anterior part.
MANDIBLE_RAMUS_RISE_MM = 15.0

# --------------------------------------------------------------------------- prosthesis (§3.3)

#: Teeth by HU (mirrored CT): enamel seeds at or above this (real enamel ~2500-3000+ HU, the phantom's
#: 2850; cortical bone stays below ~2000 HU).
TEETH_ENAMEL_MIN_HU = 2500.0
#: Above this voxel size (mm, geometric mean) the warning of teeth: hu finding no teeth adds that
#: enamel, a shell 1-2.5 mm thick, may be averaged below the enamel threshold (radiotherapy CTs such
#: as OpenKBP's: 2.7-5 mm in the plane).
TEETH_COARSE_VOXEL_MM = 1.5
#: Tooth voxels (dentine) at or above this, connected to enamel seeds (phantom: dentine 1800, cortex 1700).
TEETH_DENTINE_MIN_HU = 1750.0
#: Tooth voxels lie at most this far (mm) from the enamel: the crown and the neck, not the root.
TEETH_REACH_MM = 4.0
#: Alveolar crest points: repair-surface points between these distances (mm) from the teeth mask.
TEETH_CREST_EXCLUSION_MM = 1.2
TEETH_CREST_SHELL_MM = 4.0
#: The crest under a tooth column is the highest crest point within this lateral radius (mm).
TEETH_CREST_RADIUS_MM = 4.0
#: The crown removal solid is grown by this (mm) sideways and up so the Boolean clears the tooth surface.
TEETH_CLEARANCE_MM = 0.8
#: Prosthesis pieces smaller than this (mm^3) are dropped as debris.
PROSTHESIS_MIN_FRAGMENT_MM3 = 5.0
#: A piece of the cut part beyond prosthesis.max_shells under this share of the largest is bone the
#: region takes in apart from the part to rebuild (a ramus cut: the alveolar crest in front of it,
#: 88 mm³ beside a 5008 mm³ ramus on OpenKBP pt 189): dropped with a warning. A bigger one stops.
PROSTHESIS_MINOR_PIECE_FRACTION = 0.05
#: The defect region must overlap the repair model by at least this volume (mm^3).
PROSTHESIS_MIN_VOLUME_MM3 = 10.0

# --------------------------------------------------------------------------- mandible isolation (2)

#: Mid-sagittal plane of the bone by reflection: below this fraction of reflected bone samples
#: landing in bone the head counts as too asymmetric to tell (the box centre is the midline).
MIDSAGITTAL_MIN_SCORE = 0.5
#: A separate bone piece is the other half of a mandible with a segmental defect (a ramus stump)
#: when at least this fraction of it, mirrored across the mid-sagittal plane, lies within
#: ``MANDIBLE_FRAGMENT_MIRROR_MM`` of the kept mandible, and it is at least this large (mm^3).
MANDIBLE_FRAGMENT_MIRROR_FRACTION = 0.6
MANDIBLE_FRAGMENT_MIRROR_MM = 5.0
MANDIBLE_FRAGMENT_MIN_MM3 = 1500.0
#: Occlusal plane: up- and down-facing enamel meeting over at least this area (mm^2), within
#: height bins of this size (mm), planes tilted at most this much (deg) in the mid-sagittal frame.
OCCLUSAL_MIN_AREA_MM2 = 20.0
OCCLUSAL_BIN_MM = 0.5
OCCLUSAL_MAX_TILT_DEG = 12.0
#: The dental zone split at the occlusal plane: bone within this distance (mm) of enamel or
#: fillings and within this height (mm) of the plane (crowns are 7-11 mm high).
OCCLUSAL_TEETH_REACH_MM = 3.0
OCCLUSAL_ZONE_HALF_MM = 12.0
#: Height window (mm) on either side of a candidate occlusal plane in which the occlusal enamel of
#: the lower (facing up, below) and upper crowns (facing down, above) is counted.
OCCLUSAL_WINDOW_MM = 3.0
#: Radius (mm) of the closing of the isolated mandible mask: tunnels and slits narrower than about
#: twice this (streak leftovers, alveolar pores) are filled so the surface has few handles.
MASK_CLOSING_MM = 1.5

# --------------------------------------------------------------------------- repair model, refinements

#: Trimmed ICP of the mirror on the healthy bone next to the defect keeps this fraction of the
#: closest correspondences per step (natural asymmetry and cut faces near a defect).
REPAIR_LOCAL_TRIM_FRACTION = 0.6
#: Loft sections across a midline gap: planar rings turning from one resection plane to the other
#: (True), or rings perpendicular to the arch curve (False); see ``defect.sweep_sections``.
LOFT_PLANE_FRAMES = True

# --------------------------------------------------------------------------- joint spaces (isolation)

#: A joint space thinner than the voxels (condyle in the glenoid fossa) is a run of one or two
#: voxels (on fine grids, as many as make up JOINT_VALLEY_MAX_MM) at most (1 - this fraction)
#: as bright as the bone on both sides along an axis ...
JOINT_VALLEY_DEPTH_FRACTION = 0.25
JOINT_VALLEY_MAX_MM = 1.2
#: ... both sides being cortex: at least this fraction of the cortical HU, estimated as this
#: percentile of the HU in the bone window (metal clipped to the window's top).
JOINT_CORTEX_FRACTION = 0.7
JOINT_CORTEX_PERCENTILE = 90.0
#: Weight (mm of distance per unit of relative darkness, 1 - HU / cortical HU) of the HU term in
#: the landscape of the full-resolution watershed: dark bridges between bones become ridges.
JOINT_HU_WEIGHT_MM = 2.0
#: A defect across the symphysis leaves two halves of the mandible: two separate components that
#: are mirror images of each other across the mid-sagittal plane (at least
#: ``MANDIBLE_FRAGMENT_MIRROR_FRACTION`` of each within ``MANDIBLE_FRAGMENT_MIRROR_MM`` of the
#: other mirrored), each with at most this fraction of it across the plane.
MANDIBLE_PAIR_MAX_CROSS_FRACTION = 0.05
#: ... and a separate piece kept as mandible (a ramus stump, part of the body) reaches the lower
#: part of the kept mandible: its lowest point at most this fraction of the mandible's height
#: above the mandible's lowest point (upper crowns and maxilla lie above the alveolar crest).
MANDIBLE_FRAGMENT_LOW_FRACTION = 0.5

# --------------------------------------------------------------------------- input checks (issue 11)

#: A mask whose foreground fills more than this fraction of its grid is refused: a mandible fills a
#: few percent of a head CT and under a third of a tight crop around it; a probability map read as
#: "non-zero" or an inverted mask fills nearly all of it.
MASK_MAX_FOREGROUND_FRACTION = 0.5
#: Lattice values of the printed parts (fabrication.printed_with) and of the design agree when they
#: differ by less than this (mm): the weighed masses then belong to this design.
FABRICATION_LATTICE_TOL_MM = 1e-6

# --------------------------------------------------------------------------- mesh input (input.kind: mesh)
#: Pieces of an input mesh whose convex hull holds less than this are loose fragments (a tooth,
#: a bone chip, a segmentation island), dropped and reported, mm³. The smallest real stump of a
#: segmental defect (a condylar process) has a hull of several cm³.
MESH_MIN_FRAGMENT_MM3 = 1000.0
#: A boundary loop whose vertices all lie within this of their best-fit plane is a resection cut
#: (capped planar), mm.
MESH_CUT_PLANARITY_MM = 0.25
#: A non-planar boundary loop at most this long is an export glitch, closed, mm.
MESH_SMALL_HOLE_MM = 6.0
#: Faces within this of a plane (all three corners) are on a cut face (open samples), mm.
MESH_CUT_FACE_TOL_MM = 1e-3

# --------------------------------------------------------------------------- shape prior (coarse CT)
# Soft bone map for fitting the mean mandible: a ramp from the lower to the upper HU (partial
# volume of a 1-2 mm cortex in 3-5 mm voxels spans soft tissue to a few hundred HU above it).
PRIOR_BONE_SOFT_HU = (150.0, 700.0)
# Soft-tissue shell around the mean mandible (mm) and the weight of bone found in it.
PRIOR_SHELL_MM = 8.0
PRIOR_SHELL_WEIGHT = 0.5
# Global search: isotropic grid (mm), head nod range and step (deg), isotropic scales.
PRIOR_SEARCH_GRID_MM = 5.0
PRIOR_PITCH_RANGE_DEG = 30.0
PRIOR_PITCH_STEP_DEG = 10.0
PRIOR_SCALES = (0.85, 1.0, 1.15)
PRIOR_REFINE_MAX_EVAL = 500

# --------------------------------------------------------------------------- scaffold properties
#: Voxels across the thinnest designed feature min(2r, t - 2r) for the property voxelisation: a
#: local-thickness diameter is quantised to about a voxel, so 6 keeps it within ~17 % of that feature.
PROPERTY_VOXELS_PER_FEATURE = 6
#: Most voxels in one analysis region (each of the interior and boundary cubes): ~1.5 s of porespy
#: local thickness per phase on 2 cores; the voxel is coarsened rather than exceeding it.
PROPERTY_REGION_MAX_VOXELS = 144 ** 3
#: Side of an analysis region in lattice cells (capped by the part's bounding box).
PROPERTY_REGION_CELLS = 7.0
#: Voxels per period for the TPMS unit cell's wall and channel local thickness (scaffold.properties
#: .tpms_cell_features), refined until the thinner phase has PROPERTY_VOXELS_PER_FEATURE voxels, at
#: most TPMS_PROPERTY_CELL_VOXELS_MAX (the wrapped 3x3x3 array holds 3.0 M voxels at 48, 24 M at 96).
TPMS_PROPERTY_CELL_VOXELS = 48
TPMS_PROPERTY_CELL_VOXELS_MAX = 96
#: A TPMS's sheets are thin against its period (sheet gyroid, 3 mm, 60 %: 0.4 mm walls): its analysis
#: region is shrunk from PROPERTY_REGION_CELLS down to this many periods before the voxel is coarsened
#: (at 7 periods the sample's walls had 2.6 voxels and read 0.29 mm, at 3 periods 6 voxels).
TPMS_PROPERTY_REGION_MIN_CELLS = 3.0
#: Recommended pore size (mm) for bone ingrowth, and the least (Karageorgiou & Kaplan 2005).
PORE_RECOMMENDED_MM = (0.300, 0.600)
PORE_MIN_MM = 0.100
#: Share of the pore space that must connect to the outside.
INTERCONNECTIVITY_MIN = 0.99
#: Diameter (mm) of the smallest opening through which loose SLS powder (grains ~50-100 µm, in clumps)
#: is taken to leave a pore when the part is blasted clean; an assumption, stated in metrics.json.
POWDER_ESCAPE_MM = 0.3
#: Largest share of the pore volume that may hold trapped powder.
TRAPPED_POWDER_MAX = 0.01
#: Bulk modulus (GPa) of the sintered material when fabrication gives none: PCL, 0.3-0.4 GPa.
SOLID_MODULUS_GPA = 0.35
#: Trabecular bone: Young's modulus (GPa) and intrinsic permeability (m^2).
TRABECULAR_MODULUS_GPA = (0.01, 2.0)
TRABECULAR_PERMEABILITY_M2 = (1e-11, 1e-8)
# Local refinement bounds around the global optimum: angles (deg), scale factor range per axis,
# shift (mm).
PRIOR_REFINE_ANGLE_DEG = 12.0
PRIOR_REFINE_SCALE_RANGE = (0.85, 1.18)
PRIOR_REFINE_SHIFT_MM = 12.0
# Scale prior of the refinement: the objective is charged PRIOR_SCALE_WEIGHT * sum((ln s_i / SD)^2) / 2
# for the three axis scales s_i of the mean mandible. Unpriced, the fit on coarse CT shrinks the
# arch onto the bright body, clear of the skull base around the condyles and of the faint rami
# (OpenKBP pt_87: scales 0.84/0.67/0.81 where its clinical contour fits at 0.98/0.98/1.01), and
# the mask, bounded by the fit, loses the rami. SD: adult mandible dimensions vary by about 10 %
# (the 14 template masks spread 0.03-0.05 in log scale, OpenKBP's 112 contours 0.05-0.085).
# Weight chosen on the even-numbered OpenKBP patients (0, 0.003, 0.01, 0.03: Dice p10 0.773,
# 0.778, 0.799, 0.791) and checked on the odd ones (0.774 -> 0.802).
PRIOR_SCALE_SD = 0.1
PRIOR_SCALE_WEIGHT = 0.01

# --------------------------------------------------------------------------- one-stump defects
#: A one-stump defect (ramus, angle, condyle or the whole half behind a body cut) may hold up to
#: this fraction of the repaired or mirrored mandible (one half, plus the part of the arch behind
#: a cut in front of the canine).
DEFECT_ONE_STUMP_MAX_VOLUME_FRACTION = 0.65
#: The one-stump region is bounded by the meshes' bounds grown by this, mm.
DEFECT_ONE_STUMP_PAD_MM = 20.0
#: Warp of the mirrored segment onto the stumps (config.RepairSettings.warp_*): stump bone within
#: this of a cut is fitted (mm) ...
REPAIR_WARP_FIT_MM = 20.0
#: ... mirror vertices within this of a cut are the thin-plate control points (mm) ...
REPAIR_WARP_BAND_MM = 4.0
#: ... with one stump the fit fades out over this beyond the cut (mm; the condyle is 60-100 mm away) ...
REPAIR_WARP_BLEND_MM = 25.0
#: ... and the spline's smoothing (sum of squared misfit against bending energy).
REPAIR_WARP_SMOOTHING = 1.0
# A seed point must lie where the fitted prior is at least this likely mandible.
PRIOR_SEED_MIN_P = 0.3
#: Symmetry fit with a defect: refits after re-selecting the samples whose mirror image lands
#: outside the defect (the selection moves with the mirror).
SYMMETRY_EXCLUSION_ROUNDS = 3
#: Nearest-neighbour queries of the symmetry ICP start with this distance bound (mm) and widen it
#: (x4) until the trimmed set is found; past the maximum they are unbounded. Only speed depends on
#: these: the trimmed set is that of an unbounded query.
SYMMETRY_QUERY_BOUND_MM = 4.0
SYMMETRY_QUERY_MAX_BOUND_MM = 300.0

# --------------------------------------------------------------------------- segmentation quality
# Adult mandible volume (cm^3): clinical segmentations hold 32-94 cm^3 (shared masks); the score
# falls to 0 at half the lower and 1.5x the upper bound.
QUALITY_VOLUME_CM3 = (25.0, 130.0)
# Dice of the mask with the mean mandible fitted to it: 0 at the first, 1 at the second value.
# The mean is of clinical contours without the teeth; a mask holds the lower teeth (the phantom's
# tall crowned body scores 0.54-0.59, OpenKBP masks 0.7-0.85).
QUALITY_SHAPE_DICE = (0.35, 0.55)
# Median mirrored share by arch sector: 0 at the first, 1 at the second value.
QUALITY_SYMMETRY = (0.4, 0.7)
# A condyle is present when the mask comes within this distance (mm) of the fitted top.
QUALITY_CONDYLE_MM = 15.0
# Arch sectors (deg about the arch centre) and the body's half angle; the inferior-border band
# (mm above the lowest point of the mean mandible in a sector) and the share of it the mask must
# cover.
QUALITY_ARCH_SECTOR_DEG = 12.0
QUALITY_BODY_HALF_ANGLE_DEG = 60.0
QUALITY_BORDER_BAND_MM = 6.0
QUALITY_BORDER_MIN_COVER = 0.4
# Default threshold of the plausibility score (segmentation.min_quality).
QUALITY_MIN_SCORE = 0.5
# Coarse grids: voxels (geometric mean edge, mm) larger than this lose the thin cortex to partial
# volume; the mandible is then found with the shape prior, and the lower HU bound adapted.
COARSE_VOXEL_MM = 2.0
# The paper's window assumes voxels of at most this size (mm, its 1 mm slice rule); at a voxel of
# edge s a cortex this thick fills about CORTEX_MM / s of it, so the lower bound is brought that
# far toward soft tissue.
CORTEX_MM = 1.0
# Soft tissue level (HU) is the median of the body's voxels in this range.
SOFT_TISSUE_HU_RANGE = (-100.0, 150.0)
# The shape-prior mask: bone above the adapted bound where the fitted prior is at least this.
PRIOR_BAND_P = 0.05
QUALITY_GRID_MM = 2.0  # the quality checks run on a mask resampled to about this grid (mm)
#: The scaffold's porosity from mesh volumes (practical) may differ from the design's (exact union
#: of the n-gonal channels) by this fraction of the design value before it is a serious warning:
#: boundary cells move it by a few percent (phantom sample: +0.2 %); more means the lattice or
#: the Boolean went wrong.
POROSITY_DESIGN_MAX_REL_DIFF = 0.15
#: Defect across the midline (teeth: hu): the crest is read on the stumps up to this far (mm) beyond
#: the defect's bounding box along each axis, so at least one tooth beside each cut is in view
#: (a premolar is 7 mm wide) ...
TEETH_MIDLINE_STUMP_REACH_MM = 8.0
#: ... from repair-surface points more than this (mm) outside the region: the lofted repair over the
#: defect carries the stumps' crowns, not the crest.
TEETH_MIDLINE_REGION_MARGIN_MM = 1.0
# Template points used by the local refinement (a subset: the optimum moves far less than a voxel).
PRIOR_REFINE_POINTS = 5000
# Candidates of the global search refined and compared (separate by at least this, mm); their
# fit score is lowered by this weight times the bone-ness under the chin (context_below),
# sampled at these depths (mm) under the anterior body (this half angle about the arch centre).
PRIOR_CANDIDATES = 4
PRIOR_CANDIDATE_SEPARATION_MM = 30.0
PRIOR_BELOW_WEIGHT = 0.5
PRIOR_BELOW_MM = (10.0, 18.0, 26.0)
PRIOR_BELOW_HALF_ANGLE_DEG = 45.0
# Bone-ness under the chin (context_below): 0 score at the first, 1 at the second value.
QUALITY_BONE_BELOW = (0.35, 0.15)
# A slice holds the patient when at least this share of it is above this HU (else it is padding
# outside the scanned field of view, as radiotherapy exports fill it with -1024).
BODY_MIN_HU = -500.0
BODY_MIN_SLICE_FRACTION = 0.02
# Quick refinement of each global-search candidate (evaluations) before the winner's full one.
PRIOR_CANDIDATE_MAX_EVAL = 250
# A piece cut off the mandible by a false joint space (a valley inside one bone) is given back
# when it touches only the mandible and is at most this fraction of it.
JOINT_REJOIN_MAX_FRACTION = 0.5
#: A stump fit uses bone within this many RMS radii of the cut section's centre, across the arch.
REPAIR_WARP_ACROSS = 1.6
# The defect region is grown by this margin (mm) before it is excluded from the quality checks.
QUALITY_DEFECT_MARGIN_MM = 5.0

# Refinement of a scan's fit onto the finished mask (quality account), evaluations.
PRIOR_RECHECK_MAX_EVAL = 300
# Streak sheets: in the slices of a metal slab (and this many either side), bone whose run across
# the slices is shorter than this (mm) is streak (the alveolar process and the crowns on their
# roots run across many slices).
STREAK_SHEET_MIN_MM = 5.0
STREAK_SHEET_MARGIN_SLICES = 2
# Mask volume / fitted mean-mandible volume: score 0 -> 1 between the first pair (too little),
# 1 -> 0 between the second pair (too much).
# (the crowns and a taller body than the toothless mean: the phantom's mask is 2.0x; thin
# mandibles: OpenKBP's clinical contours of pt_101 and pt_21 are 0.52 and 0.56x, so under 0.7 is a
# warning and only under about 0.44 a refusal)
QUALITY_FILL_RATIO = ((0.35, 0.7), (2.3, 3.0))
QUALITY_CHECK_FLOOR = 0.25  # a mask with any check scoring below this is refused, whatever the mean
# Bone coverage: the deep core of the fitted mean mandible (prior at least this) and the share of
# the scan's bone there the mask must hold (score 0 at the first, 1 at the second value).
QUALITY_CORE_P = 0.7
QUALITY_BONE_COVERAGE = (0.75, 0.9)

# --------------------------------------------------------------------------- repair and symmetry plane (issue #10)
#: One stump: the stump fit and the section morph fade out over repair.warp_blend_mm beyond the
#: cut, but at most over this share of the substitute's reach beyond it (the far end, the condyle,
#: stays at the plain reflection) and over no less than the next value (mm: a steeper fade kinks
#: the border).
REPAIR_SECTION_MORPH_REACH_SHARE = 0.5
REPAIR_SECTION_MORPH_MIN_BLEND_MM = 8.0
#: Points of the two cross-sections matched at the cut, and the nearest of them averaged per vertex.
REPAIR_SECTION_MORPH_POINTS = 128
REPAIR_SECTION_MORPH_NEIGHBOURS = 6
#: The two sections at the cut may differ by at most this share of the stump's RMS radius at any
#: point; more means the mirror's section is not the same bone (a wrong plane), not a side difference.
REPAIR_SECTION_MORPH_MAX_SHARE = 0.8
#: Beyond that, the sections are matched along the mirror section's normals instead; at least this
#: share of its points must then find the stump's section within the same distance (the rest, a part
#: one side lacks, follows its neighbours). Less: the morph is refused.
REPAIR_SECTION_NORMAL_MATCH_MIN_SHARE = 0.6
#: ... and the displacements so matched are smoothed along the section (Gaussian sigma, mm): at a
#: corner of the section the normals fan out, and unsmoothed neighbours would fold the surface.
REPAIR_SECTION_NORMAL_MATCH_SMOOTH_MM = 2.0
#: The mirror's cross-section at a cut must enclose at least this share of the stump's section area
#: to be morphed onto it (or compared with it); less is a sliver of the mirror's own cut face or a
#: crumb beside the bone, not the same bone (issue 27: such a sliver, 4 mm around against a stump
#: section of ~60 mm, made the normal match's smoothing kernel longer than the loop: IndexError).
REPAIR_SECTION_MORPH_MIN_AREA_SHARE = 0.25

# --------------------------------------------------------------------------- statistical shape model (issue 27)
#: Vertices of the shape model's reference surface (the mean mandible, decimated): the coarse OpenKBP
#: contours carry the large modes only, and the fit must stay within seconds.
SHAPE_MODEL_VERTICES = 2500
#: Control vertices of the thin-plate spline in each round of the non-rigid correspondence, and the
#: spline's smoothing per round (stiff to soft: the reference first moves as a whole).
SHAPE_MODEL_CONTROL = 600
SHAPE_MODEL_SMOOTHING = (300.0, 100.0, 30.0, 10.0, 3.0, 1.0)
#: Points sampled on each training mask's surface for its correspondence.
SHAPE_MODEL_TARGET_POINTS = 6000
#: Modes kept: up to this share of the variance, at most this many.
SHAPE_MODEL_VARIANCE = 0.98
SHAPE_MODEL_MAX_MODES = 20
#: Fit to the bone left: rounds (30 left a synthetic chin 2.3 mm off, 60 0.45 mm), the first of them
#: rigid + scale only, the share of closest pairs kept each way, and the data's noise (mm; the
#: correspondences meet the masks within ~1.2 mm), which weighs the Mahalanobis prior on the weights.
SHAPE_MODEL_FIT_ITERATIONS = 60
SHAPE_MODEL_FIT_RIGID_ROUNDS = 8
SHAPE_MODEL_FIT_TRIM = 0.9
SHAPE_MODEL_FIT_NOISE_MM = 1.5
#: ... and the instance's vertices in the excluded region found anew every this many rounds.
SHAPE_MODEL_FIT_EXCLUDE_EVERY = 10
#: The repair's fit: surface points sampled on the bone left, and the margin (mm) around the defect
#: region left out of them and of the instance's pairs (the cut faces lie on the region's border).
SHAPE_MODEL_FIT_POINTS = 8000
SHAPE_MODEL_FIT_MARGIN_MM = 3.0
#: The model-guided loft (repair.model._shape_model_patch): Loop subdivisions of the fitted instance
#: before it is cut into sections (its vertices lie ~2.8 mm apart: its sections are polygons), and the
#: Gaussian smoothing (sigma, in sections along the curve and in points around each section) of the
#: residual that the instance adds to the loft.
SHAPE_MODEL_SUBDIVISIONS = 2
SHAPE_MODEL_RESIDUAL_SMOOTH = (1.5, 2.0)
#: How far into a stump (mm) the patient's own section is taken that the shape-model fill meets at
#: its cut (repair.model._cut_face_residual): off the cut face's own plane, on the bone behind it.
SHAPE_MODEL_CUT_FACE_SHIFT_MM = 0.1
#: The most (mm) that section may differ from the loft's end ring, taken 1 mm further back
#: (DEFECT_SECTION_OFFSET_MM), and still be the same bone: a surface sloping about 65 deg off the cut's normal.
SHAPE_MODEL_CUT_FACE_MAX_MM = 2.0
#: Rounds against a fill that crosses itself: the first half double the smoothing around the
#: sections each round, the next also halve the residual each round, the last drops it (the loft alone).
SHAPE_MODEL_UNFOLD_ROUNDS = 4
#: The symphysis atlas (repair.symphysis_atlas): each clinical mask's surface decimated to this many
#: triangles (edges ~1.5 mm; the masks' voxels are ~1 x 1 x 2.5 mm), and kept within this arch length
#: (mm) of its midline: a 60 mm gap plus hole_fill.tangent_length_mm (12) behind each cut, and margin.
ATLAS_FACES = 16000
ATLAS_REACH_MM = 50.0
#: Fewest atlas shapes (with mirrors) the gap must cut for their median to stand for a population.
ATLAS_MIN_SHAPES = 6
#: Most local smoothing passes over a warp or morph's displacement where it turns faces over
#: (repair.unfold); each pass moves the fold's vertices and their neighbours to their neighbourhood mean.
REPAIR_UNFOLD_ITERATIONS = 200
#: Rounds in which the seam smoothing is undone around faces that still cross (repair.smooth_seams).
REPAIR_SEAM_UNCROSS_ROUNDS = 4
#: A placed mirror whose RMS misfit on the stump's bone beside a cut is within this (mm) sits on the
#: stump: a refused morph there is a difference of the sections, not of the plane (real masks with
#: a good plane: 0.15-0.55 mm; the sample phantom 0.02 mm).
REPAIR_STUMP_MATCH_MM = 1.0
#: Holes of the screened Poisson surface (repair.hole_fill.method = poisson) up to this many
#: boundary edges are closed (pymeshlab meshing_close_holes): pinholes where the samples are sparse.
REPAIR_POISSON_MAX_HOLE_EDGES = 100
#: Jackknife of the symmetry registration (the plane's uncertainty): blocks of matched bone left out.
SYMMETRY_JACKKNIFE_BLOCKS = 4
#: Surface samples of the original mesh whose mirror images (in the region) are the substitute.
REPAIR_UNCERTAINTY_SAMPLES = 8000
#: Warn (repair_plane_uncertain) when the plane's jackknife moves the substitute by more than this
#: (95th percentile, mm): the 2 mm a condyle may be off its joint.
REPAIR_PLANE_SPREAD_WARN_MM = 2.0
#: Across the midline the mirror's healthy bone covers a cut only where it reaches this far past it
#: (mm): a plane off by d moves the reflected cut by 2 d, so a cover up to twice the spread the
#: plane is trusted to (REPAIR_PLANE_SPREAD_WARN_MM) can be the plane's error alone. Such slivers
#: (2-4 mm at 50 of 56 centred cuts on the shared masks) put the other side's face at the cut.
REPAIR_MIRROR_COVER_MIN_DEPTH_MM = 2.0 * REPAIR_PLANE_SPREAD_WARN_MM
#: ... and only where it meets the stump within this step (mm): the largest distance between the
#: stump's section at the cut and the mirror's section as far into the gap (issue 27: no step over
#: 1 mm at a stump). Beyond it the fill starts from the stump's own section, which has no step.
REPAIR_MIRROR_COVER_MAX_STEP_MM = 1.0
#: The two sections of that step lie this far either side of the cut (mm): 1 mm apart, as the step is measured.
REPAIR_COVER_STEP_HALF_MM = 0.5
#: With a defect, the candidate planes also pass through the centroid of the bone within this
#: distance (mm, LPS y) of the most anterior point (the chin's front, both sides of the midline).
SYMMETRY_FRONT_SLAB_MM = 10.0
#: Symmetry with a defect (consistency score): a sample reflected into the defect costs this share
#: of the cost of one reflected into empty space (it may have had a partner there; it is not free,
#: or a plane throwing all the bone into the defect would win).
SYMMETRY_DEFECT_COST = 0.0625
#: Direct plane search: starting tilts of the normal (deg) and evaluations per start.
SYMMETRY_SEARCH_TILT_DEG = 10.0
SYMMETRY_SEARCH_MAX_EVAL = 300
#: The ICP's plane (with a defect) is taken as slid when its consistency score is more than this
#: many times the best direct search's (seen on half defects: a slid fit about 5-6x, an unslid one 1.05x).
SYMMETRY_SLIDE_SCORE_RATIO = 1.5
#: Mid-sagittal plane from landmarks (repair.plane.landmarks): the points must spread at least this
#: far across their main line (RMS, mm) or the plane could turn about that line; none may lie more than
#: MAX_OFF_MM off their least-squares plane (a point off the midline or in another frame; midline
#: landmarks of an asymmetric face are off by a few mm); the plane must be within MAX_TILT_DEG of
#: sagittal (heads in the scanner are tilted by up to ~10-15 deg; 90 is an axial or coronal plane).
PLANE_LANDMARK_MIN_SPREAD_MM = 5.0
PLANE_LANDMARK_MAX_OFF_MM = 5.0
PLANE_LANDMARK_MAX_TILT_DEG = 30.0
#: A cut given by two points and the saw's direction: the direction must cross the line between the
#: points by at least this angle, deg, or the plane is not fixed.
PLANE_SAW_MIN_ANGLE_DEG = 10.0
#: A cut given by three or more points on it: they must spread at least this far across their main
#: line (RMS, mm; three points 8 mm apart across a body section 10 mm thick spread ~3 mm), and none may
#: lie more than MAX_OFF_MM off their plane (a saw cut is flat; points picked on a CT are within ~1 mm).
PLANE_CUT_MIN_SPREAD_MM = 2.0
PLANE_CUT_MAX_OFF_MM = 2.0

# --- the mandible's arch (repair.arch: defect.arch, the plan stage)
#: Surface samples for the arch centreline, and the polar bins (deg) about a centre behind the chin.
ARCH_SAMPLES = 60000
ARCH_BIN_DEG = 4.0
ARCH_MAX_DEG = 140.0
#: The polar centre lies this far behind the chin (the benchmark's eval_repair value), mm.
ARCH_CENTRE_BEHIND_CHIN_MM = 40.0
#: Each bin's centroid is of the surface within this height above its lowest point, mm: the body
#: below the teeth, so crowns, coronoid and condyle do not pull the line up and out (on the phantom,
#: the whole height turned the tangent at 55 mm of arc by 20 deg; 15-20 mm keeps it within 2 deg).
ARCH_BAND_MM = 20.0
#: A bin needs this many samples to give a centroid.
ARCH_MIN_BIN_SAMPLES = 50
#: A cut of defect.arch that lies in a gap (the segment already missing: a postoperative scan) is
#: moved along the arch in steps of STEP_MM, up to MAX_MM, to where the stump's bone begins, then
#: INTO_MM into it: the reduced-grid phantom's arch cuts lay 0.9 and 1.3 mm inside its gap, and the
#: mirrored segment between them did not reach the stumps.
ARCH_SNAP_STEP_MM = 0.25
ARCH_SNAP_MAX_MM = 8.0
ARCH_SNAP_INTO_MM = 0.5

# --------------------------------------------------------------------------- entry plausibility (#29)
#: Configuration YAML (config.read_yaml) and Snakemake's config (config.load_study): at most this
#: many nodes counted with every alias expanded, and at most this many aliases. The largest sample
#: study holds ~300 nodes and no alias; an alias bomb of 9 levels of 9 references expands to 4.3e8.
YAML_MAX_NODES = 100_000
YAML_MAX_ALIASES = 1_000
#: Lattice radius r and spacing t (mm) above which a lattice is no scaffold (paper: r = 1, t = 3;
#: the largest defect the phantom makes is 80 mm of arch). They also keep the cluster memory
#: estimate (workflow.snakemake_glue.Study.scaffold_mem_mb, 1/t^3) in float range.
#: The scaffold rule's memory ask (workflow.snakemake_glue.Study.scaffold_mem_mb): base (Python,
#: the prosthesis, the unit cell) plus the scaffold's estimated triangles at the bytes each costs in
#: the Boolean and its QA (lattice.estimate_memory's 380 B), for the prosthesis's volume once it
#: exists; while the workflow is planned the volume is not known and a large part is assumed
#: (55 cm^3, four times the sample prosthesis: about a hemimandible's body), so a dry run asks more.
SCAFFOLD_MEM_BASE_MB = 4000.0
SCAFFOLD_MEM_BYTES_PER_TRIANGLE = 380.0
SCAFFOLD_MEM_PLANNING_VOLUME_CM3 = 55.0
SCAFFOLD_MEM_MAX_MB = 16000
LATTICE_MAX_RADIUS_MM = 25.0
LATTICE_MAX_SPACING_MM = 100.0
#: CT voxel edge (mm) a head CT can have: the finest clinical CBCT is ~0.075 mm, the coarsest
#: OpenKBP planning CT 5.4 mm; a spacing outside is a unit or header error (m, µm, a slice count).
CT_MIN_SPACING_MM = 0.05
CT_MAX_SPACING_MM = 10.0
#: A CT (or ready mask) whose grid spans less than this (mm) along any axis cannot hold a mandible
#: (a one-slice volume; the mean mandible spans about 119 x 85 x 94 mm, a half about 60 mm).
CT_MIN_EXTENT_MM = 20.0
#: NaN voxels in a CT: up to this many are bit errors, filled from their finite neighbours and
#: warned (ct_nan_voxels); more is a broken conversion and refused.
CT_MAX_NAN_VOXELS = 100
#: Values of air and bone (HU) a CT in Hounsfield units has: the 0.1st percentile of the volume
#: (the air around the head, or the -1024 padding) at most AIR_MAX_HU; a scan whose lowest values
#: are all >= 0 holds no air in HU (raw scanner values, 0..4095) and is refused unless rescaled.
CT_AIR_MAX_HU = -500.0
CT_AIR_PERCENTILE = 0.1
CT_BONE_PERCENTILE = 99.9
#: ... and its 99.9th percentile at least this (HU): a head CT holds bone (the 28 OpenKBP scans
#: checked: 778-1469 HU); below it the volume is empty, constant, a mask, or scaled wrong.
CT_BONE_MIN_HU = 400.0
#: Mesh input (and mandible-size checks): the largest extent (mm) of the mesh's oriented bounding
#: box must lie within this range (the mean mandible spans 119 mm; a one-stump half mandible
#: ~60 mm; a mesh in metres read as mm spans 0.1 mm, one in µm 10^5 mm).
MESH_MIN_EXTENT_MM = 30.0
MESH_MAX_EXTENT_MM = 250.0
#: A mandible is an arch: its volume fills a small share of its convex hull (mean mandible 0.19,
#: the OpenKBP contour meshes 0.1-0.3, a one-stump half up to ~0.45). Above this share the mesh is
#: a lump (a sphere 0.99, a cube 1.0), not a mandible.
MESH_MAX_SOLIDITY = 0.7
#: A defect box holding more than this share of the bone (mask voxels or mesh volume) leaves no
#: healthy bone to repair from: refused at the defect.
DEFECT_BOX_MAX_BONE_FRACTION = 0.9

# --------------------------------------------------------------------------- cut faces and posture (#28)
#: Cut-face check (scaffold.cut_faces): the prosthesis's face is sectioned this far (mm) on the region's
#: side of each resection plane and the stump (original mandible) as far on the other (the faces lie on
#: the plane itself), and both are filled on an in-plane raster of this pixel (mm).
CUT_FACE_OFFSET_MM = 0.25
CUT_FACE_PIXEL_MM = 0.1
#: The stump's section is taken at least this many median mesh edges into it (a stump ending at the
#: plane is rounded by marching cubes over about one voxel: scaffold.cut_faces.stump_offset).
CUT_FACE_STUMP_OFFSET_EDGES = 1.0
#: Bounds of the cut-face check: beyond either the stage gets the serious prosthesis_cut_face_mismatch.
#: Chosen from normal cuts (benchmarks/eval_cut_faces.py: the lateral, angle, midline, half and ramus
#: cuts of eval_repair.py on the 14 shared masks, 70 cases, and the sample cases): a face's shelf on no
#: bone reached 106 mm² (median 13 over the 112 faces), its step 16.3 mm (median 1.1; a thin strip
#: where the mirrored side's section is longer than the stump's, oncologist 0522c0576); a plane laid
#: 64 deg off a stump cut square, back along the body, gave shelves of 382-836 mm² and steps of 16-92 mm
#: on 13 of 14 masks.
#: The shelf bound is about twice the normal cuts' largest; the step bound stands above the normal
#: cuts' largest step, so only a step no normal cut gives stops the stage on its own.
CUT_FACE_MAX_SHELF_MM2 = 200.0
CUT_FACE_MAX_STEP_MM = 20.0
#: A step over this within the bounds is a note (prosthesis_cut_face_step): 3 of the 70 normal cuts
#: (oncologist 0522c0576's lateral, midline and half: 12.8-16.3 mm), 0 of the sample cases.
CUT_FACE_NOTE_STEP_MM = 6.0
#: Posture (repair.posture): the condylar head is the vertices within POSTURE_CONDYLE_HEAD_MM below the most
#: superior-posterior point among those over POSTURE_CONDYLE_LATERAL_MM from the mid-sagittal plane, and
#: as far from it front to back (its whole width: a ball round the top vertex moved with the slices).
POSTURE_CONDYLE_HEAD_MM = 6.0
POSTURE_CONDYLE_LATERAL_MM = 20.0
#: ... "superior-posterior": the score height + POSTURE_CONDYLE_POSTERIOR_WEIGHT x depth (posterior), on
#: either side of a notch (a process behind a taller coronoid is searched by the same score).
POSTURE_CONDYLE_POSTERIOR_WEIGHT = 0.5
#: ... unless a process rises behind that point out of a notch (the condyle behind a taller coronoid):
#: at least POSTURE_CONDYLE_PROCESS_GAP_MM further back (the coronoid's tip lies 25-35 mm in front of
#: the condyle's in adults), the upper envelope between them (bins of POSTURE_CONDYLE_ENVELOPE_BIN_MM
#: along the plane's posterior direction) at least POSTURE_CONDYLE_NOTCH_MM below both (the sigmoid
#: notch is 10-15 mm deep; 5 mm is two slices of a 2.5 mm grid, so a stair of a stepped surface is not one).
POSTURE_CONDYLE_PROCESS_GAP_MM = 10.0
POSTURE_CONDYLE_NOTCH_MM = 5.0
POSTURE_CONDYLE_ENVELOPE_BIN_MM = 1.5
#: ... and at most this far back: a ramus is 30-35 mm wide, so bone farther behind is none of its processes
#: (a segmentation run on into the temporal bone).
POSTURE_CONDYLE_PROCESS_MAX_GAP_MM = 45.0
#: Bounds of the posture warning (repair_posture), above what intact mandibles in real CTs give, all of
#: it the head's posture in the scanner: the 14 shared masks (benchmarks/eval_cut_faces.py, intact
#: rows) roll up to 4.4 deg, turn up to 7.5 deg, left minus right condyle height up to 7.4 mm and
#: antero-posterior up to 13.3 mm; 111 OpenKBP contours (benchmarks/eval_posture.py; pt_47's plane is
#: refused) roll up to 6.5 deg (median 1.5), turn up to 8.0 deg (median 1.6), condyle height within
#: 10 mm on 108 and AP within 15 mm on 110 (the rest, pt_17, 21, 61, are coarse 4.2-5.1 mm grids; pt_17's
#: 29 mm AP is a condyle-coronoid distance: not looked at). The issue's drifted hemimandible: roll 9.5,
#: turn 6.6 deg, the rebuilt condyle 19-20 mm lower and 12-13 mm back: the roll and the height are beyond
#: these; its turn and AP shift lie within what a healthy head turned in the scanner gives.
POSTURE_MAX_ROLL_DEG = 7.0
POSTURE_MAX_TURN_DEG = 10.0
POSTURE_MAX_CONDYLE_HEIGHT_MM = 10.0
POSTURE_MAX_CONDYLE_AP_MM = 15.0

# --------------------------------------------------------------------------- one-stump plane sources (issue 28)
#: Spread (one SD: angle of the normal, deg; offset at the reference point, mm) of each mid-sagittal
#: plane source for a one-stump cut, by stump kind, against the intact mandible's own plane: the RMS
#: over the 14 shared masks (benchmarks/eval_stump_plane.py, shape model leave one patient out; half:
#: arch 2.75 deg / 1.24 mm, shape model 2.48 deg / 0.60 mm; ramus, one start from the arch plane: arch
#: 0.89 / 0.30, shape model 0.76 / 0.29). The weights of repair.plane_sources.combine_planes (inverse
#: variance) and its disagreement bound. Measured on the masks the combination is evaluated on (two
#: numbers per source, not fitted to a case).
PLANE_SOURCE_SIGMA = {"half": {"arch": (2.75, 1.24), "shape_model": (2.48, 0.60)},
                      "ramus": {"arch": (0.89, 0.30), "shape_model": (0.76, 0.29)}}
#: Per case, the arch plane's angular spread for the combination is hypot(s0, k * jackknife_deg) (its
#: jackknife, repair.symmetry, sees how well the arch left fixes the plane: Spearman +0.57 with its error
#: on the 14 half cuts), by stump kind: (s0 deg, k). On the 14 half cuts (benchmarks/eval_stump_plane.py,
#: the combination recomputed from the stored planes) the combined plane's angle to the intact one was
#: 1.82 deg median with the fixed spread, 1.06 with (1.5, 1.5), 0.99-1.41 over s0 0.5-2, k 1-2 (chosen in
#: the middle of that grid, not at its best; in-sample).
PLANE_ARCH_SIGMA_ADAPTIVE = {"half": (1.5, 1.5)}
#: Two plane sources disagree (serious warning repair_plane_sources_disagree) beyond this many times the
#: root sum of squares of their spreads, in angle or in offset.
PLANE_DISAGREEMENT_SIGMAS = 3.0
#: The shape model's fit to the bone left is started from its default placement and from the arch
#: plane turned about the vertical by each of these (deg); the fit with the lowest RMS is kept.
PLANE_SHAPE_MODEL_START_TURNS_DEG = (0.0, -4.0, 4.0)
#: Stump kinds on which repair.plane_sources.shape_model = auto uses the shape model.
PLANE_SHAPE_MODEL_KINDS = ("half",)

#: One-stump defect, before any mesh exists (segmentation.quality.defect_exclusion): the direction
#: (LPS, x for a left defect; mirrored for a right one) from any body, angle or ramus cut to the far
#: end of the lost half, the condyle: lateral, posterior and superior of the cut in a head scanned
#: upright. Only its sign against the cut's normal is used, so a head turned or tilted by tens of
#: degrees still gets the right side.
DEFECT_ONE_STUMP_FAR_END_LPS = (1.0, 1.0, 1.0)

# --------------------------------------------------------------------------- the skull's fossae (#28, repair.skull)
#: Skull surface (repair.skull.skull_surface): the CT's iso-surface at SKULL_ISO_HU (Gaussian half a voxel)
#: in the mandible's box grown by SKULL_BOX_MARGIN_MM (its upper half), without points within
#: SKULL_CLEARANCE_MM of the mandible's surface (sampled at SKULL_MANDIBLE_SAMPLES points).
SKULL_ISO_HU = 300.0
SKULL_BOX_MARGIN_MM = 30.0
SKULL_CLEARANCE_MM = 2.5
SKULL_MANDIBLE_SAMPLES = 40000
#: Fossa match: template and target need SKULL_MIN_POINTS surface points; trimmed ICP keeps this share;
#: a registration turning more than SKULL_MAX_ROTATION_DEG is no fossa match.
SKULL_MIN_POINTS = 60
SKULL_ICP_TRIM = 0.7
SKULL_MAX_ROTATION_DEG = 20.0
#: The plane's arch constraint: SKULL_ARCH_SAMPLES points of the bone left, outside the defect grown by
#: SKULL_EXCLUDE_MARGIN_MM, at a sigma of the bone plane's RMS (at least SKULL_ARCH_SIGMA_MIN_MM).
SKULL_ARCH_SAMPLES = 3000
SKULL_EXCLUDE_MARGIN_MM = 3.0
SKULL_ARCH_SIGMA_MIN_MM = 0.5
#: The fossa plane may move the mirror's bone at the cut by at most SKULL_MAX_CUT_SHIFT_MM from the bone
#: plane's (about half a body's height: the one-stump warp closes that; OpenKBP pt_9's 12.8 mm fossa
#: shift at the condylar sigma 0.1 mm left the substitute apart from the stump); the condyle's sigma is
#: doubled up to SKULL_MAX_SIGMA_MM to get there.
SKULL_MAX_CUT_SHIFT_MM = 4.0
SKULL_MAX_SIGMA_MM = 20.0
#: After the repair: the rebuilt condyle farther than this from where the fossa puts it is warned of.
SKULL_MAX_CONDYLE_FOSSA_MM = 3.0
#: Placing the rebuilt condyle into its fossa (repair.condyle, repair.skull.place_condyle): the mirror's
#: ramus is bent so its condyle goes to where the fossa puts it, unless the offset needed exceeds
#: SKULL_PLACE_MAX_OFFSET_MM (the posture bound on a condyle's height, POSTURE_MAX_CONDYLE_HEIGHT_MM:
#: more than a healthy pair of condyles differs, so the fossa match or the plane is more likely off than
#: the ramus that bent) or the field is steeper than SKULL_PLACE_MAX_GRADIENT mm per mm of surface (a
#: gradient under 1 cannot fold the surface; 0.3 is 10 mm over a 50 mm ramus with the smoothstep's
#: 1.5x peak slope), or fewer than SKULL_PLACE_MIN_BEND_MM of surface lie between where the field starts
#: (the seam's fade, the warp's blend) and the condylar head.
SKULL_PLACE_MAX_OFFSET_MM = POSTURE_MAX_CONDYLE_HEIGHT_MM
SKULL_PLACE_MAX_GRADIENT = 0.3
SKULL_PLACE_MIN_BEND_MM = 15.0
