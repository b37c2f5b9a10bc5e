"""A statistical shape model of the mandible (point-distribution model) and its fit to the bone left.

Built (:func:`build_model`, ``python -m mandible_scaffold.repair.shape_model build``) from the shared
clinical masks (Nikolov et al., arXiv:1809.04430, JMIR 2021; CTs from TCIA; CC BY 4.0) and the
OpenKBP mandible contours (Babier et al., Medical Physics 48:5549-5561, 2021; MIT licence; CTs from
TCIA), each also mirrored left-right:

1. **Reference surface**: the packaged mean mandible (:mod:`segmentation.shape_prior`, probability
   0.5 isosurface), decimated to ``n_vertices`` (a few thousand: the coarse OpenKBP grids, 2.7-5.4 mm,
   carry the large modes of arch width, height, ramus and chin, not sub-millimetre detail).
2. **Correspondence** (:func:`correspond`): the reference is placed on each shape by similarity ICP
   (``trimesh.registration.icp``), then deformed onto it by non-rigid ICP whose displacement field
   is a smoothed thin-plate spline (``scipy.interpolate.RBFInterpolator``), smoothing annealed from
   stiff to soft. Why this method: a thin-plate spline is the smoothest field through the
   closest-point pulls (least bending energy), so the reference moves as a whole where the target's
   surface is coarse or noisy (voxel steps of 4-5 mm) instead of sliding vertices along it; the pull
   is two-way (each vertex to its closest target point, each target point to its closest vertex) so
   no part of the target is left uncovered (a rigid-body CPD would need a package the project does not
   use; scipy's spline is already a dependency). A mirrored shape's correspondence is the shape's own,
   reflected and re-indexed by the reference's left-right vertex pairing (the mean is symmetric).
3. **Model** (:func:`pca_model`): generalised Procrustes (similarity), PCA of the aligned vertices;
   the modes up to ``tol.SHAPE_MODEL_VARIANCE`` of the variance are kept.

Frames: the model's mean is in its own frame (LPS axes, origin at the centroid, mm); an instance is
placed in a patient by a similarity (rotation, scale, translation) found by :func:`fit_model`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mandible_scaffold import tolerances as tol
from mandible_scaffold.errors import InputError, QAError

MODEL_FILE = Path(__file__).resolve().parents[1] / "data" / "mandible_shape_model.npz"
FLIP = np.diag([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class ShapeModel:
    """Point-distribution model.

    ``mean`` (p, 3) mm, model frame; ``modes`` (k, p, 3) unit-norm eigenvectors (flattened length 1);
    ``variances`` (k,) mm² (of the flattened coordinates); ``faces`` (f, 3) the reference's triangles;
    ``names`` the training shapes (mirrors marked ``~m``)."""

    mean: np.ndarray
    modes: np.ndarray
    variances: np.ndarray
    faces: np.ndarray
    names: tuple

    def instance(self, b) -> np.ndarray:
        """Vertices (p, 3) of the shape with mode weights ``b`` (k,) in standard deviations."""
        b = np.asarray(b, float)
        return self.mean + np.tensordot(b * np.sqrt(self.variances[: len(b)]), self.modes[: len(b)], axes=1)


# --------------------------------------------------------------------------- reference and shapes


def reference_mesh(n_vertices: int = tol.SHAPE_MODEL_VERTICES) -> trimesh.Trimesh:
    """The packaged mean mandible's 0.5 isosurface (template frame, mm), decimated to about
    ``n_vertices`` vertices, one closed shell."""
    import pymeshlab
    from skimage.measure import marching_cubes

    from mandible_scaffold.segmentation.shape_prior import load_template

    t = load_template()
    v, f, _, _ = marching_cubes(np.pad(t.prob, 1), 0.5)
    mesh = trimesh.Trimesh((v - 1) * t.spacing + t.origin, f, process=True)
    mesh = max(mesh.split(only_watertight=True), key=lambda m: abs(m.volume))
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices, mesh.faces))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=2 * n_vertices - 4, preservetopology=True,
                                                preserveboundary=True, planarquadric=True)
    m = ms.current_mesh()
    out = trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True)
    if out.volume < 0:
        out.invert()
    return out


def mirror_pairing(vertices: np.ndarray) -> np.ndarray:
    """Index of each reference vertex's left-right partner (nearest vertex to its reflection x -> -x)."""
    return cKDTree(vertices).query(vertices @ FLIP)[1]


def mask_surface_points(mask, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) LPS mm points on the marching-cubes surface of a label volume (``ct.volume.Volume``)."""
    from skimage.measure import marching_cubes

    m = np.asarray(mask.data) > 0
    if not m.any():
        raise InputError("shape model: a training mask is empty")
    v, f, _, _ = marching_cubes(np.pad(m, 1).astype(np.float32), 0.5)
    mesh = trimesh.Trimesh(mask.index_to_world(v - 1), f, process=False)
    pts, _ = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    return np.asarray(pts, float)


# --------------------------------------------------------------------------- correspondence


def _similarity_init(ref_v: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 similarity taking the reference onto the target: centroids and sizes matched, then ICP."""
    s = np.sqrt(np.mean(np.sum((target - target.mean(0)) ** 2, 1)) / np.mean(np.sum((ref_v - ref_v.mean(0)) ** 2, 1)))
    init = np.eye(4)
    init[:3, :3] *= s
    init[:3, 3] = target.mean(0) - s * ref_v.mean(0)
    mat, _, _ = trimesh.registration.icp(ref_v, target, initial=init, threshold=1e-6, max_iterations=60,
                                         reflection=False, translation=True, scale=True)
    return mat


def correspond(ref: trimesh.Trimesh, target: np.ndarray, seed: int = 0) -> tuple[np.ndarray, dict]:
    """The reference's vertices (p, 3) deformed onto ``target`` points (n, 3, LPS mm).

    Similarity ICP, then ``len(tol.SHAPE_MODEL_SMOOTHING)`` rounds of two-way closest points whose
    displacements are smoothed by a thin-plate spline through ``tol.SHAPE_MODEL_CONTROL`` control
    vertices (smoothing per round from the tolerance's schedule). Returns (vertices, info with the
    mean two-way closest-point distance, mm, after)."""
    from scipy.interpolate import RBFInterpolator

    rng = np.random.default_rng(seed)
    M = _similarity_init(np.asarray(ref.vertices, float), target)
    v = np.asarray(ref.vertices, float) @ M[:3, :3].T + M[:3, 3]
    tree_t = cKDTree(target)
    ctrl = rng.choice(len(v), min(tol.SHAPE_MODEL_CONTROL, len(v)), replace=False)
    for lam in tol.SHAPE_MODEL_SMOOTHING:
        _, it = tree_t.query(v)
        fwd = target[it] - v
        _, iv = cKDTree(v).query(target)
        back = np.zeros_like(v)
        cnt = np.bincount(iv, minlength=len(v)).astype(float)
        np.add.at(back, iv, target - v[iv])
        d = (fwd + back) / (1.0 + cnt)[:, None]
        rbf = RBFInterpolator(v[ctrl], d[ctrl], kernel="thin_plate_spline", smoothing=lam)
        v = v + rbf(v)
    a = tree_t.query(v)[0]
    b = cKDTree(v).query(target)[0]
    return v, {"distance_mm": float(np.mean(np.r_[a, b])), "scale": float(np.cbrt(np.linalg.det(M[:3, :3])))}


# --------------------------------------------------------------------------- Procrustes and PCA


def _align(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``x`` (p, 3) moved onto ``ref`` by the least-squares similarity (Umeyama, no reflection)."""
    xc, rc = x - x.mean(0), ref - ref.mean(0)
    u, s, vt = np.linalg.svd(rc.T @ xc)
    dd = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    R = u @ dd @ vt
    scale = np.trace(np.diag(s) @ dd) / np.sum(xc ** 2)
    return scale * xc @ R.T + ref.mean(0)


def procrustes(shapes: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Generalised Procrustes of (n, p, 3) corresponded shapes: each aligned to the mean by a
    similarity, the mean kept at the shapes' mean centroid size and centred; (n, p, 3) aligned."""
    size = np.mean([np.sqrt(np.sum((x - x.mean(0)) ** 2)) for x in shapes])
    mean = shapes[0] - shapes[0].mean(0)
    out = shapes
    for _ in range(iterations):
        out = np.stack([_align(x, mean) for x in shapes])
        mean = out.mean(0)
        mean = (mean - mean.mean(0)) * size / np.sqrt(np.sum((mean - mean.mean(0)) ** 2))
    return np.stack([_align(x, mean) for x in shapes])


def pca_model(aligned: np.ndarray, faces, names, variance: float = tol.SHAPE_MODEL_VARIANCE,
              max_modes: int = tol.SHAPE_MODEL_MAX_MODES) -> ShapeModel:
    """PCA of Procrustes-aligned shapes (n, p, 3): the modes up to ``variance`` of the total."""
    n, p, _ = aligned.shape
    mean = aligned.mean(0)
    X = (aligned - mean).reshape(n, -1)
    _, s, vt = np.linalg.svd(X, full_matrices=False)
    var = s ** 2 / max(n - 1, 1)
    keep = int(min(max_modes, np.searchsorted(np.cumsum(var) / var.sum(), variance) + 1, n - 1))
    return ShapeModel(mean, vt[:keep].reshape(keep, p, 3), var[:keep], np.asarray(faces), tuple(names))


def save_model(model: ShapeModel, path=MODEL_FILE, **meta) -> None:
    """Write the model (float32, compressed) by a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, mean=model.mean.astype(np.float32), modes=model.modes.astype(np.float32),
                        variances=model.variances.astype(np.float64), faces=model.faces.astype(np.int32),
                        names=np.array(model.names), **{k: np.asarray(v) for k, v in meta.items()})
    tmp.replace(path)


def load_model(path=None) -> ShapeModel:
    path = Path(path or MODEL_FILE)
    if not path.exists():
        raise InputError(f"shape model: {path} not found; build it with python -m mandible_scaffold.repair.shape_model "
                         "build (see the module), or use repair.hole_fill.method: loft")
    with np.load(path) as z:
        return ShapeModel(z["mean"].astype(float), z["modes"].astype(float), z["variances"].astype(float),
                          z["faces"].astype(np.int64), tuple(str(x) for x in z["names"]))


# --------------------------------------------------------------------------- fit to the bone left


def _umeyama(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R, t) of the least-squares similarity taking points ``x`` (n, 3) onto ``y``."""
    xm, ym = x.mean(0), y.mean(0)
    xc, yc = x - xm, y - ym
    u, sv, vt = np.linalg.svd(yc.T @ xc)
    dd = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    R = u @ dd @ vt
    s = float(np.trace(np.diag(sv) @ dd) / np.sum(xc ** 2))
    return s, R, ym - s * R @ xm


def _pairs(X: np.ndarray, valid: np.ndarray, target: np.ndarray, tree_t, trim: float):
    """Two-way closest pairs (vertex index, target point) between the instance's valid vertices and
    the target, each direction trimmed to its closest ``trim`` share."""
    vi = np.flatnonzero(valid)
    d1, i1 = tree_t.query(X[vi])
    k1 = d1 <= np.quantile(d1, trim)
    d2, i2 = cKDTree(X[vi]).query(target)
    k2 = d2 <= np.quantile(d2, trim)
    return np.r_[vi[k1], vi[i2[k2]]], np.vstack([target[i1[k1]], target[k2]])


def fit_model(model: ShapeModel, target: np.ndarray, excluded=None, init=None,
              iterations: int = tol.SHAPE_MODEL_FIT_ITERATIONS, fit_modes: bool = True) -> tuple[np.ndarray, dict]:
    """Fit the model to points of the bone left: similarity (rotation, scale, translation) and mode
    weights with a Mahalanobis prior (a Gaussian on the weights in standard deviations).

    ``target``: (n, 3) LPS mm surface points of the bone left (the defect region and its margin
    already left out, so the cut faces are not in it); ``excluded``: callable (m, 3) -> bool, the
    instance's vertices that have no bone to meet (in the defect region and its margin), left out of
    the pairs; ``init``: 4x4 similarity from the model frame (default: centroids and sizes matched,
    axes as they are: the model frame has LPS axes). Each round: two-way closest pairs trimmed to
    ``tol.SHAPE_MODEL_FIT_TRIM`` (robust to what the model has and the bone lacks), the similarity by
    Umeyama, then the weights by ridge least squares in the model frame, each pair weighted so the
    data count as one observation per vertex with noise ``tol.SHAPE_MODEL_FIT_NOISE_MM``.
    ``fit_modes`` False: the weights stay zero (the mean shape, posed and scaled onto the bone).

    Returns (vertices (p, 3) LPS mm, info: weights b, scale, RMS of the pairs, rounds, seconds)."""
    import time

    t0 = time.time()
    target = np.asarray(target, float)
    if len(target) < 100:
        raise QAError(f"shape model fit: only {len(target)} points of bone left to fit to; check the defect planes "
                      "or use repair.hole_fill.method: loft")
    p, k = len(model.mean), len(model.variances)
    Phi = model.modes.reshape(k, -1).T * np.sqrt(model.variances)[None, :]      # (3p, k): per SD
    if init is None:
        sz = np.sqrt(np.mean(np.sum((target - target.mean(0)) ** 2, 1)) /
                     np.mean(np.sum((model.mean - model.mean.mean(0)) ** 2, 1)))
        s, R, t = sz, np.eye(3), target.mean(0) - sz * model.mean.mean(0)
    else:
        init = np.asarray(init, float)
        s = float(np.cbrt(np.linalg.det(init[:3, :3])))
        R, t = init[:3, :3] / s, init[:3, 3]
    tree_t = cKDTree(target)
    b = np.zeros(k)
    rms = float("nan")
    for it in range(iterations):
        Y = model.instance(b)
        X = s * Y @ R.T + t
        if it % tol.SHAPE_MODEL_FIT_EXCLUDE_EVERY == 0:    # the region test is the costly part of a round
            valid = ~excluded(X) if excluded is not None else np.ones(p, bool)
        if valid.sum() < 50:
            raise QAError("shape model fit: the model has almost no part outside the defect region; check the "
                          "defect planes or use repair.hole_fill.method: loft")
        vi, y = _pairs(X, valid, target, tree_t, tol.SHAPE_MODEL_FIT_TRIM)
        s, R, t = _umeyama(Y[vi], y)
        if fit_modes and it >= tol.SHAPE_MODEL_FIT_RIGID_ROUNDS:
            yl = (y - t) @ R / s                                                 # model frame
            rows = (3 * vi[:, None] + np.arange(3)[None, :]).ravel()
            A = Phi[rows]
            r = (yl - model.mean[vi]).ravel()
            w = p / len(vi)
            lam = (tol.SHAPE_MODEL_FIT_NOISE_MM / s) ** 2
            # einsum, not the threaded BLAS: on the shared 2 cores at load ~12 BLAS's threads spun for
            # 60 of the fit's 65 s (a tall, thin product; the synthetic test took 2.7 s)
            AtA, Atr = np.einsum("ij,ik->jk", A, A), np.einsum("ij,i->j", A, r)
            b = np.linalg.solve(w * AtA + lam * np.eye(k), w * Atr)
        rms = float(np.sqrt(np.mean(np.sum((s * model.instance(b)[vi] @ R.T + t - y) ** 2, 1))))
    X = s * model.instance(b) @ R.T + t
    return X, {"weights_sd": b.tolist(), "mahalanobis": float(np.linalg.norm(b)), "scale": s, "rms_mm": rms,
               "rounds": iterations, "seconds": time.time() - t0}


# --------------------------------------------------------------------------- training set and build


def training_shapes(shared: Path, openkbp: int | None = None) -> list[tuple[str, str, Path]]:
    """(name, patient, file) of the training shapes under ``shared`` (the shared data folder): the 14
    clinical masks (both annotators of a case are one patient; 0522c0727a and b, two scans of the
    same case number, are counted as one patient too) and the OpenKBP contours (the first
    ``openkbp`` of them by patient number; None: all)."""
    out = []
    for f in sorted((shared / "mandible_masks").glob("validation_*.nrrd")):
        _, annotator, case = f.stem.split("_", 2)
        out.append((f"nikolov_{annotator}_{case}", f"nikolov_{case.rstrip('ab')}", f))
    kbp = sorted((shared / "openkbp_train").glob("*_mandible.nii.gz"),
                 key=lambda p: int(p.name.split("_")[2]))
    for f in kbp[:openkbp]:
        pid = "_".join(f.name.split("_")[1:3])
        out.append((f"openkbp_{pid}", f"openkbp_{pid}", f))
    return out


def corresponded_shape(ref: trimesh.Trimesh, path: Path, cache: Path | None = None,
                       cached_only: bool = False) -> tuple[np.ndarray, np.ndarray, dict]:
    """(shape, mirrored shape, info): the reference deformed onto a training mask's surface and onto
    its mirror image (x -> -x), (p, 3) mm each; cached as ``cache/<file stem>.npz`` when given
    (``cached_only``: (None, None, info) for a shape not in the cache yet)."""
    from mandible_scaffold.ct.readers import read_volume_file

    key = cache / (path.name.split(".")[0] + ".npz") if cache else None
    if key is not None and key.exists():
        with np.load(key) as z:
            return z["shape"], z["mirror"], {"distance_mm": float(z["distance_mm"]), "cached": True}
    if cached_only:
        return None, None, {"cached": False}
    pts = mask_surface_points(read_volume_file(path), tol.SHAPE_MODEL_TARGET_POINTS)
    x, info = correspond(ref, pts)
    xm, infom = correspond(ref, pts @ FLIP)
    info = {"distance_mm": 0.5 * (info["distance_mm"] + infom["distance_mm"])}
    if key is not None:
        key.parent.mkdir(parents=True, exist_ok=True)
        tmp = key.with_suffix(".tmp.npz")
        np.savez(tmp, shape=x, mirror=xm, distance_mm=info["distance_mm"])
        tmp.replace(key)
    return x, xm, info


def build_model(shared: Path, out: Path = MODEL_FILE, cache: Path | None = None, openkbp: int | None = None,
                exclude_patients: tuple = (), cached_only: bool = False) -> tuple[ShapeModel, dict]:
    """Correspond every training shape (and its mirror), Procrustes, PCA, and write the model.

    ``exclude_patients``: patients left out (leave-one-patient-out evaluation); ``cached_only``: only
    the shapes already in ``cache``. Returns (model, info)."""
    import time

    ref = reference_mesh()
    names, patients, shapes, dist = [], [], [], []
    t0 = time.time()
    for name, patient, f in training_shapes(shared, openkbp):
        if patient in exclude_patients:
            continue
        try:
            x, xm, info = corresponded_shape(ref, f, cache, cached_only)
        except (OSError, ValueError, KeyError):
            if not cached_only:
                raise
            continue     # being written by a build running beside
        if x is None:
            continue
        names += [name, name + "~m"]
        patients += [patient, patient]
        shapes += [x, xm]
        dist.append(info["distance_mm"])
    if len(shapes) < 4:
        raise InputError(f"shape model: only {len(shapes)} training shapes under {shared}; it needs the shared "
                         "mandible_masks and openkbp_train folders")
    aligned = procrustes(np.stack(shapes))
    model = pca_model(aligned, ref.faces, names)
    info = {"shapes": len(shapes), "patients": len(set(patients)), "modes": len(model.variances),
            "explained": (np.cumsum(model.variances) / np.sum(np.var(aligned.reshape(len(shapes), -1), axis=0,
                                                                         ddof=1))).tolist(),
            "correspondence_distance_mm_median": float(np.median(dist)), "seconds": time.time() - t0}
    if out is not None:
        save_model(model, out, explained=info["explained"], patients=np.array(patients))
    return model, info


def model_measures(aligned: np.ndarray, patients, modes=(1, 2, 3, 5, 10, 15, 20), n_samples: int = 200,
                   seed: int = 0) -> dict:
    """The three usual measures of a shape model, by number of modes M (mean vertex distance, mm):
    ``compactness`` (share of the variance in the first M modes), ``generalisation`` (each patient's
    shapes, mirrors included, left out of the PCA, aligned to its mean and projected onto M modes:
    how far the projection stays from the shape, mean over patients), ``specificity`` (``n_samples``
    instances drawn from M modes at random: how far each lies from the nearest training shape)."""
    n, p, _ = aligned.shape
    patients = np.asarray(patients)
    X = aligned.reshape(n, -1)
    full = pca_model(aligned, np.zeros((0, 3), int), [""] * n, variance=1.0, max_modes=max(modes))
    tot = np.sum(np.var(X, axis=0, ddof=1))
    out = {"modes": list(modes), "compactness": [float(np.sum(full.variances[:m]) / tot) for m in modes]}
    gen = np.zeros((len(set(patients)), len(modes)))
    for i, pt in enumerate(sorted(set(patients))):
        keep = patients != pt
        loo = pca_model(aligned[keep], np.zeros((0, 3), int), [""] * int(keep.sum()), variance=1.0,
                        max_modes=max(modes))
        for x in aligned[~keep]:
            xa = _align(x, loo.mean).ravel() - loo.mean.ravel()
            for j, m in enumerate(modes):
                P = loo.modes[:m].reshape(min(m, len(loo.variances)), -1)
                r = xa - P.T @ (P @ xa)
                gen[i, j] += np.mean(np.linalg.norm(r.reshape(p, 3), axis=1)) / np.sum(~keep)
    out["generalisation_mm"] = gen.mean(axis=0).tolist()
    rng = np.random.default_rng(seed)
    spec = []
    for m in modes:
        b = rng.standard_normal((n_samples, min(m, len(full.variances))))
        d = [np.min(np.mean(np.linalg.norm((full.instance(bb)[None] - aligned), axis=2), axis=1)) for bb in b]
        spec.append(float(np.mean(d)))
    out["specificity_mm"] = spec
    return out


def training_set(shared: Path, cache: Path, openkbp: int | None = None) -> tuple[list, list, np.ndarray]:
    """(names, patients, Procrustes-aligned shapes (n, p, 3)) of the cached correspondences."""
    ref = reference_mesh()
    names, patients, shapes = [], [], []
    for name, patient, f in training_shapes(shared, openkbp):
        x, xm, _ = corresponded_shape(ref, f, cache, cached_only=True)
        if x is not None:
            names += [name, name + "~m"]
            patients += [patient, patient]
            shapes += [x, xm]
    return names, patients, procrustes(np.stack(shapes))


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m mandible_scaffold.repair.shape_model",
                                 description="Build the mandible shape model from the shared data.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("shared", type=Path, help="the shared data folder (holds mandible_masks/ and openkbp_train/)")
    b.add_argument("--out", type=Path, default=MODEL_FILE)
    b.add_argument("--cache", type=Path, default=None, help="folder for the correspondences (e.g. benchmarks/out/shape_model)")
    b.add_argument("--openkbp", type=int, default=None, help="only the first N OpenKBP contours")
    e = sub.add_parser("evaluate", help="compactness, generalisation (leave one patient out), specificity")
    e.add_argument("shared", type=Path)
    e.add_argument("--cache", type=Path, required=True)
    e.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.cmd == "evaluate":
        import json

        names, patients, aligned = training_set(a.shared, a.cache)
        res = model_measures(aligned, patients)
        print(f"{len(names)} shapes, {len(set(patients))} patients")
        print("| modes | compactness | generalisation mm | specificity mm |\n|---|---|---|---|")
        for m, c, g, sp in zip(res["modes"], res["compactness"], res["generalisation_mm"], res["specificity_mm"]):
            print(f"| {m} | {100 * c:.1f} % | {g:.2f} | {sp:.2f} |")
        if a.json:
            a.json.write_text(json.dumps(res, indent=1))
        return 0
    model, info = build_model(a.shared, a.out, a.cache, a.openkbp)
    ex = info["explained"]
    print(f"{a.out}: {info['shapes']} shapes ({info['patients']} patients, mirrors included), "
          f"{len(model.mean)} points, {info['modes']} modes; explained variance "
          + ", ".join(f"{k + 1}: {100 * e:.1f} %" for k, e in enumerate(ex[:10]))
          + f"; correspondence distance median {info['correspondence_distance_mm_median']:.2f} mm; "
          f"{info['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
