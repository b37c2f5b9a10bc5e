"""Posture of the repair (issue #28, item 3): the plane's roll and turn against the scanner's axes,
the rebuilt condyle against the native one, and the warning beyond the bounds."""

from __future__ import annotations

import numpy as np
import pytest

from mandible_scaffold import tolerances as tol
from mandible_scaffold.repair.posture import CODE, condyle_centre, plane_posture, posture
from mandible_scaffold.repair.symmetry import reflection_matrix


def rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {"y": np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]),      # x towards +z for deg > 0
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]  # x towards +y for deg > 0


def test_roll_and_turn_of_the_plane_normal():
    x = np.array([1.0, 0, 0])
    assert plane_posture(rot("y", 9.5) @ x)["roll_deg"] == pytest.approx(9.5)
    assert plane_posture(rot("y", 9.5) @ x)["turn_deg"] == pytest.approx(0.0, abs=1e-9)
    p = plane_posture(-(rot("z", -6.6) @ x))        # the sign of a normal does not matter
    assert p["turn_deg"] == pytest.approx(-6.6) and p["roll_deg"] == pytest.approx(0.0, abs=1e-9)
    assert plane_posture(rot("z", 6.6) @ rot("y", 9.5) @ x)["tilt_deg"] == pytest.approx(
        np.degrees(np.arccos(np.cos(np.radians(9.5)) * np.cos(np.radians(6.6)))))


@pytest.fixture(scope="module")
def mandible():
    from mandible_scaffold.repair.model import synthetic_mandible

    return synthetic_mandible()


def test_condyles_of_a_symmetric_mandible_are_mirror_images(mandible):
    plane = {"point": [0, 0, 0], "normal": [1, 0, 0]}
    left, right = condyle_centre(mandible, plane, "left"), condyle_centre(mandible, plane, "right")
    assert left[0] > 30 and right[0] < -30
    assert np.allclose(left * [-1, 1, 1], right, atol=0.5)
    assert left[2] > 40                             # the top of the ramus, not the body


def test_rebuilt_condyle_in_a_rolled_posture_is_reported_and_warned(mandible):
    """The repair as the mirror makes it when the bone left has rolled: the native half reflected
    across a plane rolled by 9.5 deg (its top leaning to the right). The rebuilt condyle lands where the
    reflection puts the native one: higher by about twice its distance from the plane times sin(9.5 deg)."""
    import trimesh

    n = rot("y", 9.5) @ np.array([1.0, 0, 0])
    S = reflection_matrix([0, 0, 0], n)
    rebuilt_half = mandible.copy().apply_transform(S)
    keep = mandible.vertices[:, 0] < 0                  # the native (right) half of the original
    original = mandible.submesh([np.flatnonzero(keep[mandible.faces].all(axis=1))], append=True)
    repaired = trimesh.util.concatenate([original, rebuilt_half.submesh(
        [np.flatnonzero((rebuilt_half.vertices[:, 0] > 0)[rebuilt_half.faces].all(axis=1))], append=True)])
    plane = {"point": [0, 0, 0], "normal": n.tolist()}
    out = posture(plane, original, repaired, side="left", one_stump=True)
    assert out["roll_deg"] == pytest.approx(9.5) and abs(out["turn_deg"]) < 1e-9
    native = condyle_centre(original, plane, "right")
    expect = S[:3, :3] @ native + S[:3, 3]
    c = out["condyle"]
    assert np.allclose(c["rebuilt_mm"], expect, atol=1.0)
    assert c["height_diff_mm"] == pytest.approx(expect[2] - native[2], abs=1.0)
    assert c["height_diff_mm"] > tol.POSTURE_MAX_CONDYLE_HEIGHT_MM
    assert c["height_diff_mm"] == pytest.approx(2 * abs(native[0]) * np.sin(np.radians(9.5)), rel=0.25)
    (w,) = out["warnings"]
    assert w["code"] == CODE and not w["serious"]
    assert "rolled +9.5°" in w["message"] and "higher" in w["message"]
    # the same repair with the scanner's own plane: nothing to warn of but the condyle
    upright = posture({"point": [0, 0, 0], "normal": [1, 0, 0]}, mandible, mandible, side="left", one_stump=True)
    assert upright["warnings"] == [] and abs(upright["condyle"]["height_diff_mm"]) < 0.5
    # two stumps: no condyle is rebuilt, only the plane is reported
    assert "condyle" not in posture(plane, original, repaired, side="left", one_stump=False)


def _ramus_points(coronoid_top_mm: float) -> np.ndarray:
    """Points filling a left ramus seen from the side (y posterior, z superior, x 30..40 mm lateral):
    a coronoid in front (tip at y 5 mm, z ``coronoid_top_mm``), the sigmoid notch (z 42 mm at y 15),
    and the condyle behind it (a head round its centre at y 26, z 48, radius 4)."""
    y, z = np.meshgrid(np.arange(0.0, 32.0, 0.5), np.arange(0.0, 80.0, 0.5), indexing="ij")
    y, z = y.ravel(), z.ravel()
    ramus = z <= 40.0
    coronoid = (z <= coronoid_top_mm - 3.0 * np.abs(y - 5.0)) & (y < 12)
    neck = (np.abs(y - 25.0) <= 3.0) & (z <= 48.0)
    head = (y - 26.0) ** 2 + (z - 48.0) ** 2 <= 16.0
    notch = (y >= 8) & (y <= 22) & (z <= 42.0 - 0.02 * (y - 15.0) ** 2)
    keep = ramus | coronoid | neck | head | notch
    pts = [np.c_[np.full(keep.sum(), x), y[keep], z[keep]] for x in (30.0, 35.0, 40.0)]
    return np.vstack(pts)


def test_condyle_is_the_process_behind_a_taller_coronoid():
    """A coronoid that out-scores the condyle (tip 72 mm against the head's 52: the case of a head
    tilted chin-down, or a contour drawn higher in front: 7 sides of 250 in the shared masks and
    OpenKBP contours) is not taken: the condyle is the process behind the sigmoid notch. With a lower
    coronoid nothing changes."""
    import trimesh

    plane = {"point": [0, 0, 0], "normal": [1, 0, 0]}
    for tip in (72.0, 45.0):
        pts = _ramus_points(tip)
        cloud = trimesh.Trimesh(vertices=pts, faces=np.zeros((0, 3), int), process=False)
        c = condyle_centre(cloud, plane, "left")
        assert 21.0 < c[1] < 31.0 and 43.0 < c[2] < 53.0, (tip, c)
    # the old rule's pick (the top of score S + P / 2) is the coronoid's tip here: the test can fail
    pts = _ramus_points(72.0)
    score = pts[:, 2] + 0.5 * pts[:, 1]
    assert pts[np.argmax(score), 1] < 12.0


def _tilted_ramus_points(coronoid_top_mm: float) -> np.ndarray:
    """As :func:`_ramus_points`, but the condylar process's upper edge rises forward from its round
    back (top z 52 mm at y 26) to z 54 at y 16 (0.2 mm per mm: a head tilted as on a coarse contour),
    so its highest point lies 10 mm in front of its most superior-posterior one."""
    y, z = np.meshgrid(np.arange(0.0, 32.0, 0.5), np.arange(0.0, 80.0, 0.5), indexing="ij")
    y, z = y.ravel(), z.ravel()
    ramus = z <= 40.0
    coronoid = (z <= coronoid_top_mm - 3.0 * np.abs(y - 5.0)) & (y < 12)
    notch = (y >= 8) & (y < 16) & (z <= 42.0)
    front = (y >= 16) & (y <= 26) & (z <= 52.0 + 0.2 * (26.0 - y))
    back = (y > 26) & ((y - 26.0) ** 2 + (z - 48.0) ** 2 <= 16.0)
    keep = ramus | coronoid | notch | front | back | ((y > 26) & (y <= 30) & (z <= 48.0))
    return np.vstack([np.c_[np.full(keep.sum(), x), y[keep], z[keep]] for x in (30.0, 35.0, 40.0)])


def test_condyle_centre_does_not_jump_when_the_coronoid_starts_to_win():
    """Coronoid and condyle scoring nearly alike (pt_37 of OpenKBP): a coronoid tip 1.5 mm lower or
    higher decides which wins the score, and the centre must not move with it. The process behind
    the notch is searched by the same score as the condyle itself; its highest vertex (the old rule)
    lies 10 mm in front, and a 1.5 mm bend of a rebuilt ramus moved the centre by 11 mm there."""
    import trimesh

    plane = {"point": [0, 0, 0], "normal": [1, 0, 0]}
    centres = []
    for tip in (61.5, 63.5):      # the condyle's score is 52 + 26 / 2 = 65, the tip's tip + 5 / 2
        pts = _tilted_ramus_points(tip)
        cloud = trimesh.Trimesh(vertices=pts, faces=np.zeros((0, 3), int), process=False)
        centres.append(condyle_centre(cloud, plane, "left"))
        score = pts[:, 2] + 0.5 * pts[:, 1]
        assert (pts[np.argmax(score), 1] < 12.0) == (tip > 62.5)       # which one wins, as designed
    assert np.linalg.norm(centres[0] - centres[1]) < 1.0, centres
    assert 22.0 < centres[1][1] < 30.0, centres[1]
    # the old rule's pick behind the notch, the process's highest vertex, lies 10 mm in front
    pts = _tilted_ramus_points(63.5)
    proc = pts[pts[:, 1] >= 16.0]
    assert proc[np.argmax(proc[:, 2]), 1] < 17.0


def test_condyle_centre_agrees_between_two_annotators_of_one_patient():
    """Real masks (Nikolov et al., CC BY 4.0; 2.5 mm slices): the two annotators of one patient draw
    the same joints, so their condyle centres must agree. A ball round the head's top vertex gave
    centres 7.2 mm (0522c0727b, left) and 9.0 mm (TCGA-CV-5978, right) apart, the top lying anywhere
    along a head flattened by the slices; the head's whole top: 1.9 and 2.4 mm (2.8 mm while the
    process behind a taller coronoid was taken at its highest vertex; 3 mm bound)."""
    from conftest import benchmark_module, shared_path

    from mandible_scaffold.repair.symmetry import find_symmetry_plane

    ev = benchmark_module("eval_repair")
    for case in ("0522c0727b", "TCGA-CV-5978"):
        centres = {}
        for annotator in ("oncologist", "radiographer"):
            mesh = ev.mask_mesh(shared_path("mandible_masks", f"validation_{annotator}_{case}.nrrd"))
            plane = find_symmetry_plane(mesh)
            centres[annotator] = [condyle_centre(mesh, plane, side) for side in ("left", "right")]
        for a, b in zip(centres["oncologist"], centres["radiographer"]):
            assert np.linalg.norm(a - b) < 3.0, case
