"""CT → mandible mask (paper §3.1): bone window, artefact clean-up and isolation of the mandible.

The mandible touches other bones in a CT: the condyles lie in the glenoid fossae of the skull
base (temporomandibular joint), the lower teeth meet the upper teeth in occlusion, and metal
streaks, calcified ligaments or partial volume may bridge it to the spine or hyoid. A plain
threshold plus connected components therefore returns mandible, skull and spine as one piece.

Method (:func:`isolate_mandible`), chosen to work on CTs it was not tuned to:

1. **Bone window** ``hu_min <= HU <= hu_max``; **metal** is ``HU > hu_max`` or, when the scanner
   clips, the saturated maximum value. Metal is added to the bone (fillings belong to teeth).
2. **Streaks**: in each slab of slices holding metal (plus one slice either side), bone that is
   thin in-plane (removed by a 2-D opening of radius ``STREAK_HALF_WIDTH_MM``) or fleeting (in
   fewer than 2 of 3 consecutive slices: streak patterns change from slice to slice, anatomy does
   not) is removed unless the bone of the two slices bounding the slab, interpolated through it
   as signed distance maps, lies within ``STREAK_SUPPORT_MM`` (real thin bone such as a ramus wall
   continues through the slab). Metal present in 2 of 3 slices (a filling) is always kept;
   saturated pixels of a single slice are streak.
3. **Islands** below ``min_island_mm3`` are removed; with ``fill_cavities``, enclosed axial
   holes up to ``CANCELLOUS_HOLE_MAX_MM2`` (cancellous bone inside cortical rings) are filled so
   that the erosion sees the real thickness of the ramus and condylar neck.
4. **Progressive erosion**: the Euclidean distance to the background (in mm, so anisotropic
   voxels are handled exactly) is computed once; ``distance > r`` is the bone eroded by ``r``.
   ``r`` grows in small steps up to ``max_separation_mm`` until one eroded component looks like
   a mandible in the patient frame: left-right, antero-posterior and supero-inferior extents
   and volume in the ranges of ``tolerances.MANDIBLE_*`` and a U-shaped arch open posteriorly
   (bone across the midline in front, two separate rami behind, nothing on the midline behind
   — the skull, the vertebrae and the palate all have bone there) whose back rises at least
   ``MANDIBLE_RAMUS_RISE_MM`` above its front (rami; rejects the maxilla). Among several, the lowest
   one wins (the mandible lies below the skull base; the hyoid is rejected by its size). With
   ``seed_mm`` the component holding the seed is followed instead and only its size is checked.
   Fine scans are searched on a coarse grid (``tolerances.SEPARATION_GRID_MM``).
5. **Geodesic reconstruction**: a marker-based watershed of the negated distance map, inside
   the original bone mask, grows every large eroded component back. Fronts meet where the
   bone is narrowest — the joint space, the occlusal plane — so the cut follows the contact.
   Small eroded fragments (loose teeth, coronoid tips) carry no marker and are flooded from
   the neighbour with the widest bone connection: lower teeth stay with the mandible (their
   roots sit in it), upper teeth with the maxilla — unless an upper tooth is joined to the
   maxilla more thinly than to the lower teeth (known limitation: on the phantom a few upper
   teeth in tight occlusion end up in the mandible). Small regions left over are merged into the
   neighbour they share most surface with. On a coarse search the watershed is repeated at full
   resolution around the mandible.
6. **Cavities** enclosed by the mandible (cancellous bone below ``hu_min``) are filled, and the
   largest connected piece is kept.

All anatomical criteria are in the patient frame (LPS: x to the patient's left, y posterior,
z superior), whatever the voxel axes, spacing or direction cosines of the scan.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage as ndi

from . import tolerances as tol
from .config import SegmentationSettings
from .errors import InputError
from .volume import Volume

log = logging.getLogger(__name__)

_CONN6 = ndi.generate_binary_structure(3, 1)
_CONN26 = ndi.generate_binary_structure(3, 3)


# --------------------------------------------------------------------------- bone window


def bone_mask(hu: Volume, hu_min: float = tol.BONE_HU_MIN, hu_max: float = tol.BONE_HU_MAX) -> np.ndarray:
    """Boolean mask of ``hu_min <= HU <= hu_max``.

    Raises
    ------
    InputError
        When no voxel falls in the window (usually a volume that is not in HU).
    """
    data = hu.data
    mask = (data >= hu_min) & (data <= hu_max)
    if not mask.any():
        lo, hi = float(data.min()), float(data.max())
        src = hu.meta.get("source", "the CT volume")
        raise InputError(
            f"{src}: no voxel lies in the bone window {hu_min:g}..{hu_max:g} HU; the volume's values "
            f"range {lo:g}..{hi:g}. In HU air is about -1000, soft tissue 0..100 and bone above 500: "
            f"if the values are not HU, fix the rescale (input.hu_slope / input.hu_offset, e.g. "
            f"hu_offset: -1024 for raw values where air is 0), or set segmentation.hu_min/hu_max.")
    return mask


def _metal_mask(data: np.ndarray, hu_min: float, hu_max: float) -> tuple[np.ndarray, dict]:
    """Metal: above ``hu_max``, or saturated at a clipping plateau of the scanner's maximum."""
    metal = data > hu_max
    info = {"above_hu_max": int(np.count_nonzero(metal)), "clip_value": None, "clipped": 0}
    vmax = data.max()
    if vmax <= hu_max and vmax >= hu_min + tol.CLIP_PLATEAU_MIN_ABOVE_BONE_HU:
        at_max = data == vmax
        n_max = int(np.count_nonzero(at_max))
        # A plateau: many voxels share exactly the maximum, far more than the values just below.
        near = int(np.count_nonzero((data < vmax) & (data >= vmax - 10)))
        if n_max >= tol.CLIP_PLATEAU_MIN_VOXELS and n_max > 5 * max(near, 1):
            metal |= at_max
            info.update(clip_value=float(vmax), clipped=n_max)
    info["voxels"] = int(np.count_nonzero(metal))
    return metal, info


def _disk(radius_px: np.ndarray) -> np.ndarray:
    """2-D elliptic structuring element with radii (ri, rj) in pixels."""
    ri, rj = (max(1, int(np.ceil(r - 1e-6))) for r in radius_px)
    ii, jj = np.mgrid[-ri:ri + 1, -rj:rj + 1]
    return (ii / (ri + 0.5)) ** 2 + (jj / (rj + 0.5)) ** 2 <= 1.0


def _signed_distance_2d(sl: np.ndarray, sp: np.ndarray) -> np.ndarray:
    """Signed in-plane distance to a slice's bone (mm; negative inside, +inf for an empty slice)."""
    if not sl.any():
        return np.full(sl.shape, np.inf, np.float32)
    out = ndi.distance_transform_edt(~sl, sampling=sp)
    inside = ndi.distance_transform_edt(sl, sampling=sp)
    return (out - inside).astype(np.float32)


def _remove_streaks(bone: np.ndarray, metal: np.ndarray, spacing: np.ndarray) -> dict:
    """Remove metal streaks from the slices near metal (in place).

    Slices are along the k axis (the acquisition axis; streak artefacts lie in-plane). Each run
    of slices holding metal, widened by one slice, is a *slab*. In a slab slice, structures thinner
    than about ``2 * STREAK_HALF_WIDTH_MM`` (what a 2-D opening removes) are streak candidates.
    Real thin bone (a ramus wall, a cortical plate) continues through the slab: it is kept where
    the bone of the two slices bounding the slab, interpolated through it as signed distance
    maps (shape-based interpolation), lies within ``STREAK_SUPPORT_MM``. Thin structures away
    from that — streak lines, the bridges they form between teeth and across the mouth, spikes
    on the teeth — are removed. Metal itself is kept.
    """
    nk = bone.shape[2]
    ks = np.flatnonzero(metal.any(axis=(0, 1)))
    info = {"slabs": [], "voxels_removed": 0}
    if ks.size == 0:
        return info
    in_zone = np.zeros(nk, bool)
    in_zone[np.clip(np.concatenate([ks - 1, ks, ks + 1]), 0, nk - 1)] = True
    edges = np.flatnonzero(np.diff(np.concatenate([[0], in_zone.astype(int), [0]])))
    disk = _disk(tol.STREAK_HALF_WIDTH_MM / spacing[:2])
    sp2 = spacing[:2]
    for k0, k1 in zip(edges[::2], edges[1::2] - 1):
        below, above = k0 - 1, k1 + 1
        sdf_a = _signed_distance_2d(bone[:, :, below] & ~metal[:, :, below], sp2) if below >= 0 else None
        sdf_b = _signed_distance_2d(bone[:, :, above] & ~metal[:, :, above], sp2) if above < nk else None
        removed = 0
        orig = bone[:, :, max(k0 - 1, 0):min(k1 + 2, nk)].copy()
        metal_orig = metal[:, :, max(k0 - 1, 0):min(k1 + 2, nk)]
        for k in range(k0, k1 + 1):
            sl = bone[:, :, k]
            o = k - max(k0 - 1, 0)
            # Streak patterns change from slice to slice; anatomy does not (2 of 3 slices agree).
            votes = orig[:, :, max(o - 1, 0):o + 2].sum(axis=2, dtype=np.uint8)
            fleeting = sl & (votes < 2)
            thin = (sl & ~ndi.binary_opening(sl, disk)) | fleeting
            # Real metal (a filling, an implant) spans slices; saturated streak pixels do not.
            mvotes = metal_orig[:, :, max(o - 1, 0):o + 2].sum(axis=2, dtype=np.uint8)
            thin &= ~(metal[:, :, k] & (mvotes >= 2))
            if not thin.any():
                continue
            if sdf_a is not None and sdf_b is not None:
                t = (k - below) / (above - below)
                sdf = (1 - t) * sdf_a + t * sdf_b if np.isfinite(sdf_a).all() and np.isfinite(sdf_b).all() \
                    else np.minimum(sdf_a, sdf_b)
            else:
                sdf = sdf_a if sdf_a is not None else sdf_b
            streak = thin & (sdf > tol.STREAK_SUPPORT_MM)
            removed += int(np.count_nonzero(streak))
            bone[:, :, k] = sl & ~streak
        info["slabs"].append({"slices": [int(k0), int(k1)], "voxels_removed": removed})
        info["voxels_removed"] += removed
    return info


def _fill_small_holes_2d(mask: np.ndarray, axis: int, max_pixels: int) -> np.ndarray:
    """Fill enclosed in-plane holes up to ``max_pixels`` in every slice along ``axis``."""
    out = mask.copy()
    for k in range(mask.shape[axis]):
        idx = [slice(None)] * 3
        idx[axis] = k
        sl = mask[tuple(idx)]
        if not sl.any():
            continue
        holes = ndi.binary_fill_holes(sl) & ~sl
        if not holes.any():
            continue
        hl, _ = ndi.label(holes)
        small = np.bincount(hl.ravel()) <= max_pixels
        small[0] = False
        out[tuple(idx)] = sl | small[hl]
    return out


def _remove_islands(mask: np.ndarray, min_voxels: int) -> tuple[np.ndarray, int]:
    lab, n = ndi.label(mask, _CONN26)
    if n == 0:
        return mask, 0
    sizes = np.bincount(lab.ravel())
    keep = sizes >= max(min_voxels, 1)
    keep[0] = False
    return keep[lab], int(n - np.count_nonzero(keep[1:]))


# --------------------------------------------------------------------------- anatomy


def _features(points_mm: np.ndarray, r: float, volume_mm3: float) -> dict:
    """Extents (grown back by the erosion radius), volume and the U-shape test in LPS."""
    lo, hi = points_mm.min(axis=0), points_mm.max(axis=0)
    ext = hi - lo + 2 * r
    width, depth, height = (float(e) for e in ext)
    xc = 0.5 * (lo[0] + hi[0])
    x, y = points_mm[:, 0], points_mm[:, 1]
    d = max(hi[1] - lo[1], 1e-6)
    half = 0.15 * width
    front = y <= lo[1] + 0.2 * d
    back = y >= lo[1] + 0.6 * d
    f_front_mid = float(np.mean(np.abs(x[front] - xc) < half)) if front.any() else 0.0
    f_back_mid = float(np.mean(np.abs(x[back] - xc) < half)) if back.any() else 1.0
    f_back_l = float(np.mean(x[back] > xc + 0.25 * width)) if back.any() else 0.0
    f_back_r = float(np.mean(x[back] < xc - 0.25 * width)) if back.any() else 0.0
    u_shape = f_front_mid >= 0.2 and f_back_mid <= 0.05 and min(f_back_l, f_back_r) >= 0.15
    # Rami: the back of the arch rises well above its front (condyles and coronoids above the
    # chin and incisors); the maxilla and the palate do not.
    z = points_mm[:, 2]
    rise = float(z[back].max() - z[front].max()) + 0.0 if back.any() and front.any() else 0.0
    return {
        "width_mm": round(width, 1), "depth_mm": round(depth, 1), "height_mm": round(height, 1),
        "volume_mm3": round(float(volume_mm3), 0),
        "centroid_mm": [round(float(c), 1) for c in points_mm.mean(axis=0)],
        "z_min_mm": round(float(lo[2]), 1),
        "u_shape": bool(u_shape),
        "ramus_rise_mm": round(rise, 1),
        "u_metrics": {"front_midline": round(f_front_mid, 3), "back_midline": round(f_back_mid, 3),
                      "back_left": round(f_back_l, 3), "back_right": round(f_back_r, 3)},
    }


def _mandible_reasons(f: dict, seeded: bool) -> list[str]:
    """Why a component is *not* mandible-like (empty list: it is)."""
    out = []
    checks = [("width_mm", tol.MANDIBLE_WIDTH_MM, "left-right extent"),
              ("depth_mm", tol.MANDIBLE_DEPTH_MM, "antero-posterior extent"),
              ("height_mm", tol.MANDIBLE_HEIGHT_MM, "supero-inferior extent"),
              ("volume_mm3", tol.MANDIBLE_VOLUME_MM3, "volume")]
    for key, (lo, hi), name in checks:
        if seeded and key != "volume_mm3":
            lo = 0.0  # a seeded search only has to be small enough to be separated
        if not lo <= f[key] <= hi:
            out.append(f"{name} {f[key]:g} outside {lo:g}..{hi:g}")
    if not seeded and not f["u_shape"]:
        out.append("not a U-shaped arch open posteriorly")
    if not seeded and f["ramus_rise_mm"] < tol.MANDIBLE_RAMUS_RISE_MM:
        out.append(f"back of the arch rises {f['ramus_rise_mm']:g} mm above its front, less than "
                   f"{tol.MANDIBLE_RAMUS_RISE_MM:g} mm (no rami)")
    return out


# --------------------------------------------------------------------------- grids


def _block_reduce(mask: np.ndarray, f: tuple[int, int, int]) -> np.ndarray:
    """Majority vote over blocks of ``f`` voxels (shape must be a multiple of ``f``)."""
    if f == (1, 1, 1):
        return mask
    s = mask.shape
    acc = mask.reshape(s[0] // f[0], f[0], s[1] // f[1], f[1], s[2] // f[2], f[2])
    return acc.sum(axis=(1, 3, 5), dtype=np.uint16) * 2 >= np.prod(f)


def _upsample(arr: np.ndarray, f: tuple[int, int, int]) -> np.ndarray:
    for ax, n in enumerate(f):
        if n > 1:
            arr = np.repeat(arr, n, axis=ax)
    return arr


def _watershed(dist: np.ndarray, markers: np.ndarray, mask: np.ndarray) -> np.ndarray:
    from skimage.segmentation import watershed

    # Deepest bone floods first; fronts meet at the narrowest necks.
    return watershed(-dist, markers=markers, mask=mask, connectivity=1)


def _merge_small(labels: np.ndarray, target: int, max_voxels: int) -> tuple[np.ndarray, list[int]]:
    """Merge labels smaller than ``max_voxels`` into the neighbour they share most faces with,
    when that neighbour is ``target`` (small pieces of other bones stay where they are)."""
    merged = []
    sizes = np.bincount(labels.ravel())
    small = [l for l in np.flatnonzero(sizes) if l not in (0, target) and sizes[l] < max_voxels]
    if not small:
        return labels, merged
    for l in small:
        region = labels == l
        sl = ndi.find_objects(region.astype(np.uint8))[0]
        sl = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in sl)
        reg = region[sl]
        shell = ndi.binary_dilation(reg, _CONN6) & ~reg
        neigh = labels[sl][shell]
        neigh = neigh[(neigh != 0) & (neigh != l)]
        if neigh.size and np.bincount(neigh).argmax() == target:
            labels[region] = target
            merged.append(int(l))
    return labels, merged


# --------------------------------------------------------------------------- isolation


def isolate_mandible(hu: Volume, settings: SegmentationSettings | None = None) -> tuple[Volume, dict]:
    """Mask of the mandible (with the lower teeth) from an HU volume.

    Parameters
    ----------
    hu : Volume
        CT in Hounsfield units, affine to LPS mm.
    settings : SegmentationSettings
        HU window, island size, cavity filling, optional seed point (LPS mm) and the largest
        erosion tried.

    Returns
    -------
    mask : Volume
        Boolean mask on the grid of ``hu``.
    report : dict
        JSON-ready account: components found at each erosion, erosion used, chosen component
        and why, voxels, volume.

    Raises
    ------
    InputError
        Empty bone window, seed outside the volume or not in bone, no mandible-like
        component, or an empty mask after isolation.
    """
    s = settings or SegmentationSettings()
    spacing = hu.spacing
    vv = hu.voxel_volume
    report: dict = {"method": "window + streak removal + progressive erosion + watershed reconstruction",
                    "hu_window": [s.hu_min, s.hu_max], "spacing_mm": [round(float(v), 4) for v in spacing]}

    data = hu.data
    bone = bone_mask(hu, s.hu_min, s.hu_max)
    metal, minfo = _metal_mask(data, s.hu_min, s.hu_max)
    report["metal"] = minfo
    bone |= metal

    # Crop to the bone (plus a margin) so every later step works on the smallest box.
    nz = [np.flatnonzero(bone.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    f = tuple(max(1, int(np.floor(tol.SEPARATION_GRID_MM / sp + 1e-6))) for sp in spacing)
    lo = [max(int(n[0]) - 2 * fi, 0) for n, fi in zip(nz, f)]
    hi = [min(int(n[-1]) + 1 + 2 * fi, sh) for n, fi, sh in zip(nz, f, bone.shape)]
    hi = [l + ((h - l) // fi) * fi if (h - l) >= fi else h for l, h, fi in zip(lo, hi, f)]
    crop = tuple(slice(l, h) for l, h in zip(lo, hi))
    if any((h - l) < fi for l, h, fi in zip(lo, hi, f)):
        f = (1, 1, 1)
    B = bone[crop].copy()
    del bone
    M = metal[crop]
    del metal
    report["crop_index"] = [[int(l), int(h)] for l, h in zip(lo, hi)]
    crop_affine = hu.affine.copy()
    crop_affine[:3, 3] = hu.index_to_world(np.array([lo], float))[0]

    report["streaks"] = _remove_streaks(B, M, spacing)
    B, n_islands = _remove_islands(B, int(np.ceil(s.min_island_mm3 / vv)))
    report["islands_removed"] = n_islands
    if not B.any():
        raise InputError(f"{hu.meta.get('source', 'CT')}: no bone left after removing islands below "
                         f"{s.min_island_mm3:g} mm^3; check the HU window or segmentation.min_island_mm3")

    # Cancellous bone inside thin cortical rings (ramus, condylar neck, body) is often below
    # hu_min; filling small enclosed holes slice by slice (axial) makes these sections solid, so
    # the erosion and the watershed see the bone's real thickness, not that of its cortex.
    zaxis = int(np.argmax(np.abs(hu.direction[2])))
    in_plane = [a for a in range(3) if a != zaxis]
    px_area = float(spacing[in_plane[0]] * spacing[in_plane[1]])
    Bfill = _fill_small_holes_2d(B, zaxis, int(tol.CANCELLOUS_HOLE_MAX_MM2 / px_area))
    report["cancellous_voxels_filled"] = int(np.count_nonzero(Bfill) - np.count_nonzero(B))
    if s.fill_cavities:
        B = Bfill
    del Bfill

    # Seed point.
    seed_idx = None
    if s.seed_mm is not None:
        ijk = hu.world_to_index(np.array([s.seed_mm], float))[0]
        rnd = np.round(ijk).astype(int)
        if np.any(rnd < 0) or np.any(rnd >= np.array(hu.shape)):
            raise InputError(f"segmentation.seed_mm {list(s.seed_mm)} lies outside the volume (voxel "
                             f"{np.round(ijk, 1).tolist()} of shape {list(hu.shape)}); give a point inside "
                             f"the mandible in LPS mm")
        local = rnd - np.array(lo)
        inside = np.all(local >= 0) and np.all(local < np.array(B.shape))
        r_px = np.maximum(np.ceil(1.5 / spacing).astype(int), 1)
        win = tuple(slice(max(c - r, 0), c + r + 1) for c, r in zip(local, r_px)) if inside else None
        if not inside or not B[win].any():
            val = float(data[tuple(rnd)])
            raise InputError(f"segmentation.seed_mm {list(s.seed_mm)} is not in bone (HU {val:g} at voxel "
                             f"{rnd.tolist()}; bone window {s.hu_min:g}..{s.hu_max:g}); move it inside "
                             f"the mandible")
        seed_idx = local

    # Coarse grid for the erosion search.
    Bc = _block_reduce(B, f)
    sp_c = spacing * np.array(f)
    vv_c = vv * np.prod(f)
    c_affine = crop_affine.copy()
    c_affine[:3, :3] = crop_affine[:3, :3] * np.array(f)
    c_affine[:3, 3] = crop_affine[:3, 3] + crop_affine[:3, :3] @ ((np.array(f) - 1) / 2.0)
    report["search_grid_mm"] = [round(float(v), 4) for v in sp_c]
    dist = ndi.distance_transform_edt(Bc, sampling=sp_c).astype(np.float32)
    seed_c = None if seed_idx is None else np.minimum(seed_idx // np.array(f), np.array(Bc.shape) - 1)

    def world(idx):
        return idx @ c_affine[:3, :3].T + c_affine[:3, 3]

    def orig_volume(comp_mask, sl, r):
        """Bone volume within r of an eroded component: the component grown back."""
        pad = [int(np.ceil(r / sp)) + 1 for sp in sp_c]
        big = tuple(slice(max(a.start - p, 0), a.stop + p) for a, p in zip(sl, pad))
        cm = comp_mask[big]
        if r <= 0:
            return float(np.count_nonzero(cm)) * vv_c
        d = ndi.distance_transform_edt(~cm, sampling=sp_c)
        return float(np.count_nonzero((d <= r) & Bc[big])) * vv_c

    radii = np.arange(0.0, s.max_separation_mm + 1e-6, tol.SEPARATION_STEP_MM)
    history = []
    chosen = None
    for r in radii:
        eroded = dist > r
        lab, n = ndi.label(eroded, _CONN6)
        if n == 0:
            history.append({"erosion_mm": float(r), "components": 0})
            break
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        objs = ndi.find_objects(lab)
        order = np.argsort(sizes)[::-1]
        if seed_c is not None:
            lid = _seed_label(lab, seed_c, r, sp_c)
            cand_ids = [lid] if lid else []
        else:
            cand_ids = [int(l) for l in order[:12] if sizes[l] * vv_c >= 0.02 * tol.MANDIBLE_VOLUME_MM3[0]]
        cands = []
        for l in cand_ids:
            sl = objs[l - 1]
            comp = lab[sl] == l
            pts = world(np.argwhere(comp) + np.array([a.start for a in sl]))
            # Shape first (cheap); the grown-back volume only for components that pass it.
            feat = _features(pts, float(r), comp.sum() * vv_c)
            reasons = _mandible_reasons(feat, seed_c is not None)
            if not [x for x in reasons if not x.startswith("volume ")]:
                feat["volume_mm3"] = round(orig_volume(lab == l, sl, float(r)), 0)
                reasons = _mandible_reasons(feat, seed_c is not None)
            else:
                feat["volume_note"] = "eroded volume (shape already rules it out)"
            feat["label"] = int(l)
            feat["reasons_not_mandible"] = reasons
            cands.append(feat)
        n_big = int(np.count_nonzero(sizes * vv_c >= tol.SEPARATION_MARKER_MIN_MM3))
        history.append({"erosion_mm": float(r), "components": int(n), "components_over_marker_size": n_big,
                        "largest": [{k: v for k, v in c.items() if k != "u_metrics"} for c in cands[:4]]})
        ok = [c for c in cands if not c["reasons_not_mandible"]]
        if seed_c is not None and not cand_ids:
            raise InputError(f"segmentation.seed_mm {list(s.seed_mm)}: the bone at the seed vanished at "
                             f"{r:g} mm erosion before the mandible came free; move the seed into a thicker "
                             f"part of the mandible (the body near the chin) or lower max_separation_mm")
        if ok:
            chosen = min(ok, key=lambda c: c["centroid_mm"][2])  # the lowest mandible-like bone
            chosen["why"] = ("component holding segmentation.seed_mm, small enough to be separate"
                             if seed_c is not None else
                             "lowest component with mandible-like extents, volume and a posteriorly open "
                             f"U-shaped arch ({len(ok)} such)")
            break
    report["erosion_search"] = history
    if chosen is None:
        last = history[-1]
        found = "; ".join(
            f"component {c['label']}: {c['width_mm']:g} x {c['depth_mm']:g} x {c['height_mm']:g} mm, "
            f"{c['volume_mm3'] / 1000:.1f} cm^3 ({', '.join(c['reasons_not_mandible'])})"
            for c in last.get("largest", [])) or "no bone"
        err = InputError(
            f"{hu.meta.get('source', 'CT')}: no mandible-like bone component found with erosion up to "
            f"{s.max_separation_mm:g} mm; at {last['erosion_mm']:g} mm: {found}. Give a point inside the "
            f"mandible as segmentation.seed_mm (LPS mm), check the HU window (segmentation.hu_min/hu_max, "
            f"input rescale), or raise segmentation.max_separation_mm")
        err.report = report  # the erosion search, for the stage's log
        raise err
    r = chosen["erosion_mm"] = float(r)
    report["erosion_mm"] = r
    report["chosen"] = chosen

    # Markers: the mandible plus every other large eroded component; fragments get flooded.
    lab_id = chosen["label"]
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    big = sizes * vv_c >= tol.SEPARATION_MARKER_MIN_MM3
    big[lab_id] = True
    relabel = np.zeros(sizes.size, np.int32)
    ids = np.flatnonzero(big)
    relabel[ids] = np.arange(1, ids.size + 1)
    target = int(relabel[lab_id])
    markers = relabel[lab]
    del lab
    labels = _watershed(dist, markers, Bc)
    del markers
    labels, merged = _merge_small(labels, target,
                                  int(tol.SEPARATION_MERGE_FRACTION * np.count_nonzero(labels == target)))
    report["markers"] = int(ids.size)
    report["merged_fragments"] = len(merged)

    if f != (1, 1, 1):
        mand_c = labels == target
        # Full-resolution watershed in the box of the mandible (plus a margin).
        box = ndi.find_objects(mand_c.astype(np.uint8))[0]
        m = [int(np.ceil(6.0 / sp)) for sp in sp_c]
        box = tuple(slice(max(b.start - mi, 0), min(b.stop + mi, n)) for b, mi, n in zip(box, m, Bc.shape))
        fine = tuple(slice(b.start * fi, b.stop * fi) for b, fi in zip(box, f))
        Bf = B[fine]
        dist_f = ndi.distance_transform_edt(Bf, sampling=spacing).astype(np.float32)
        core = _upsample(np.where(dist[box] > r + 0.5 * sp_c.max(), labels[box], 0), f)
        core[~Bf] = 0
        lab_f = _watershed(dist_f, core.astype(np.int32), Bf)
        del core, dist_f
        mand = np.zeros_like(B)
        mand[fine] = lab_f == target
        del lab_f
    else:
        mand = labels == target
    del labels, dist

    # Cavities and fragments.
    if s.fill_cavities and mand.any():
        box = ndi.find_objects(mand.astype(np.uint8))[0]
        before = int(np.count_nonzero(mand[box]))
        mand[box] = ndi.binary_fill_holes(mand[box])
        report["cavity_voxels_filled"] = int(np.count_nonzero(mand[box])) - before
    lab, n = ndi.label(mand, _CONN26)
    if n == 0:
        raise InputError(f"{hu.meta.get('source', 'CT')}: the mandible mask is empty after isolation; "
                         f"check the HU window and segmentation.seed_mm")
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    keep = int(sizes.argmax())
    report["pieces_dropped"] = int(n - 1)
    report["pieces_dropped_mm3"] = float((sizes.sum() - sizes[keep]) * vv)
    mand = lab == keep
    del lab

    out = np.zeros(hu.shape, bool)
    out[crop] = mand
    voxels = int(np.count_nonzero(out))
    report["voxels"] = voxels
    report["volume_mm3"] = float(voxels * vv)
    lo_v, hi_v = tol.MANDIBLE_VOLUME_MM3
    if not lo_v <= report["volume_mm3"] <= hi_v:
        report.setdefault("warnings", []).append(
            f"mandible volume {report['volume_mm3'] / 1000:.1f} cm^3 outside the usual {lo_v / 1000:g}.."
            f"{hi_v / 1000:g} cm^3")
    log.info("mandible: erosion %.2f mm, %d voxels, %.0f mm^3", r, voxels, report["volume_mm3"])
    return hu.with_data(out, segmentation="mandible"), report


def _seed_label(lab: np.ndarray, seed: np.ndarray, r: float, sp: np.ndarray) -> int:
    """Label of the eroded component at, or nearest to, the seed voxel (0 when none is near)."""
    if lab[tuple(seed)]:
        return int(lab[tuple(seed)])
    rad = np.ceil((r + 1.5) / sp).astype(int) + 1
    win = tuple(slice(max(c - w, 0), c + w + 1) for c, w in zip(seed, rad))
    sub = lab[win]
    pts = np.argwhere(sub > 0)
    if pts.size == 0:
        return 0
    off = np.array([w.start for w in win])
    d = np.linalg.norm((pts + off - seed) * sp, axis=1)
    return int(sub[tuple(pts[d.argmin()])])
