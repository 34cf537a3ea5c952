"""Palm normal, roll, palm frame and the roll holder: synthetic palms at known poses and the real landmark files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from camteleop.errors import InvalidInputError
from camteleop.perception.hands import load_hand_landmarks
from camteleop.perception.orientation import RollHolder, palm_orientation, roll_quat_xyzw
from camteleop.types import HandLandmarks

WIDTH, HEIGHT = 640, 480
SCALE_PX = 1500.0  # pixels per metre of hand


def _palm_local(side: str) -> np.ndarray:
    """21 points (metres) in the palm frame: x wrist -> middle MCP, z out of the palm, y = z x x."""
    p = np.zeros((21, 3))
    # For a right hand y points to the little finger; a left hand is its mirror image (thumb on +y).
    s = 1.0 if side == "Right" else -1.0
    mcps = {5: (0.085, -0.03), 9: (0.09, 0.0), 13: (0.085, 0.018), 17: (0.075, 0.035)}
    for base, (x, y) in mcps.items():
        for k in range(4):  # straight fingers along x
            p[base + k] = (x + 0.03 * k, s * y, 0.0)
    for k, pt in enumerate([(0.02, -0.02, 0.0), (0.04, -0.045, 0.01), (0.06, -0.06, 0.015), (0.08, -0.07, 0.02)]):
        p[1 + k] = (pt[0], s * pt[1], pt[2])
    return p


def _rotation(fingers: np.ndarray, normal: np.ndarray) -> np.ndarray:
    x = fingers / np.linalg.norm(fingers)
    z = normal - (normal @ x) * x
    z /= np.linalg.norm(z)
    return np.column_stack([x, np.cross(z, x), z])


def _hand(camera_R_palm: np.ndarray, side: str | None = "Right", mirrored_image: bool = False) -> HandLandmarks:
    """Image landmarks of a hand with the given palm frame, 0.6 m in front of the camera."""
    local = _palm_local(side or "Right")
    p_camera = local @ camera_R_palm.T
    u = WIDTH / 2 + SCALE_PX * p_camera[:, 0]
    v = HEIGHT / 2 + SCALE_PX * p_camera[:, 1]
    if mirrored_image:
        u = WIDTH - u
    xyz = np.column_stack([u / WIDTH, v / HEIGHT, SCALE_PX * p_camera[:, 2] / WIDTH])
    return HandLandmarks(xyz, None, side, 1.0, (WIDTH, HEIGHT))


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


@pytest.mark.parametrize("roll_deg", [-170, -135, -90, -45, -10, 0, 30, 60, 90, 120, 150, 179])
def test_known_roll_gives_phi_quaternion_and_frame(roll_deg: float) -> None:
    phi = math.radians(roll_deg)
    normal = np.array([math.cos(phi), math.sin(phi), 0.0])  # palm sideways: well conditioned
    R = _rotation(np.array([0.0, 0.0, -1.0]), normal)  # fingers point at the camera
    o = palm_orientation(_hand(R), roll_min_sin=0.35)
    assert o.well_conditioned
    np.testing.assert_allclose(o.normal_camera, normal, atol=1e-9)
    assert _wrap(o.roll_rad - phi) == pytest.approx(0.0, abs=1e-9)
    q = np.array(o.roll_quat_xyzw)
    expected = np.array([-math.sin(phi / 2), 0.0, 0.0, math.cos(phi / 2)])
    assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-9  # q and -q: same rotation
    np.testing.assert_allclose(np.array(o.camera_R_palm), R, atol=1e-9)


def test_palm_frame_is_orthonormal_right_handed_for_a_tilted_palm() -> None:
    R = _rotation(np.array([0.3, -1.0, -0.4]), np.array([0.8, 0.1, -0.5]))
    o = palm_orientation(_hand(R))
    M = np.array(o.camera_R_palm)
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-9)
    assert np.linalg.det(M) == pytest.approx(1.0)
    np.testing.assert_allclose(M, R, atol=1e-9)


def test_aspect_ratio_is_undone() -> None:
    # 45 degrees in metric terms is about 53 degrees in normalised 640x480 units: the correction matters.
    phi = math.radians(45)
    R = _rotation(np.array([0.0, 0.0, -1.0]), np.array([math.cos(phi), math.sin(phi), 0.0]))
    hand = _hand(R)
    assert palm_orientation(hand).roll_rad == pytest.approx(phi, abs=1e-9)
    no_size = HandLandmarks(hand.image_xyz, None, "Right", 1.0, None)
    assert abs(palm_orientation(no_size).roll_rad - phi) > math.radians(3)


def test_palm_facing_camera_is_ill_conditioned_and_holder_keeps_last_good_roll() -> None:
    holder = RollHolder()
    facing = palm_orientation(_hand(_rotation(np.array([0.0, -1.0, 0.0]), np.array([0.05, 0.02, -1.0]))))
    assert not facing.well_conditioned
    assert np.array(facing.normal_camera)[2] < -0.99  # out of the palm = towards the camera
    assert holder.update(facing) is None  # nothing good yet
    assert holder.update(None) is None

    phi = math.radians(70)
    good = palm_orientation(_hand(_rotation(np.array([0.0, 0.0, -1.0]), np.array([math.cos(phi), math.sin(phi), 0]))))
    assert good.well_conditioned
    assert holder.update(good) == good.roll_quat_xyzw
    assert holder.update(facing) == good.roll_quat_xyzw
    assert holder.update(None) == good.roll_quat_xyzw
    assert holder.value == good.roll_quat_xyzw
    holder.reset()
    assert holder.value is None
    assert holder.update(facing) is None


@pytest.mark.parametrize(("sideways", "expected"), [(0.30, False), (0.40, True)])
def test_conditioning_threshold(sideways: float, expected: bool) -> None:
    normal = np.array([sideways, 0.0, -math.sqrt(1 - sideways**2)])
    o = palm_orientation(_hand(_rotation(np.array([0.0, -1.0, 0.0]), normal)), roll_min_sin=0.35)
    assert o.well_conditioned is expected
    assert palm_orientation(_hand(_rotation(np.array([0.0, -1.0, 0.0]), normal)), roll_min_sin=0.0).well_conditioned


@pytest.mark.parametrize("roll_deg", [-120, -30, 0, 45, 100])
def test_left_hand_normal_points_out_of_its_palm_and_mirrors_the_right(roll_deg: float) -> None:
    phi = math.radians(roll_deg)
    normal = np.array([math.cos(phi), math.sin(phi), 0.3])
    R = _rotation(np.array([0.0, 0.2, -1.0]), normal)
    left = palm_orientation(_hand(R, "Left"))
    np.testing.assert_allclose(left.normal_camera, R[:, 2], atol=1e-9)  # the palm's own z
    np.testing.assert_allclose(np.array(left.camera_R_palm), R, atol=1e-9)

    # The mirror image (x -> -x) of a right hand is a left hand: its normal is the mirrored normal.
    right = _hand(R, "Right")
    mirror_xyz = np.array(right.image_xyz)
    mirror_xyz[:, 0] = 1.0 - mirror_xyz[:, 0]
    mirrored_left = palm_orientation(HandLandmarks(mirror_xyz, None, "Left", 1.0, (WIDTH, HEIGHT)))
    n_right = np.array(palm_orientation(right).normal_camera)
    np.testing.assert_allclose(mirrored_left.normal_camera, n_right * [-1, 1, 1], atol=1e-9)
    assert _wrap(mirrored_left.roll_rad - (math.pi - palm_orientation(right).roll_rad)) == pytest.approx(0, abs=1e-9)
    # With the wrong side the normal would point out of the back of the hand.
    wrong = palm_orientation(HandLandmarks(mirror_xyz, None, "Right", 1.0, (WIDTH, HEIGHT)))
    np.testing.assert_allclose(wrong.normal_camera, -np.array(mirrored_left.normal_camera), atol=1e-9)


def test_mirrored_image_gives_the_real_camera_frame() -> None:
    phi = math.radians(30)
    normal = np.array([math.cos(phi), math.sin(phi), 0.0])
    R = _rotation(np.array([0.0, 0.0, -1.0]), normal)
    selfie = _hand(R, "Right", mirrored_image=True)
    o = palm_orientation(selfie, mirrored=True)
    np.testing.assert_allclose(o.normal_camera, normal, atol=1e-9)
    assert o.roll_rad == pytest.approx(phi)


def test_unknown_side_is_treated_as_right() -> None:
    R = _rotation(np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0]))
    right = _hand(R, "Right")
    unknown = HandLandmarks(right.image_xyz, None, None, 1.0, right.image_size)
    assert palm_orientation(unknown).normal_camera == palm_orientation(right).normal_camera


def test_roll_quaternion_formula() -> None:
    assert roll_quat_xyzw(0.0) == (-0.0, 0.0, 0.0, 1.0)
    q = roll_quat_xyzw(math.pi / 2)
    assert q == pytest.approx((-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))


def test_degenerate_palm_is_rejected() -> None:
    with pytest.raises(InvalidInputError, match="degenerate"):
        palm_orientation(HandLandmarks(np.zeros((21, 3))))
    line = np.zeros((21, 3))
    line[:, 0] = np.linspace(0, 1, 21)  # every point on one line: no palm plane
    with pytest.raises(InvalidInputError, match="degenerate"):
        palm_orientation(HandLandmarks(line))
    with pytest.raises(InvalidInputError, match="roll_min_sin"):
        palm_orientation(_hand(np.eye(3)), roll_min_sin=1.5)


def test_real_landmark_files_give_valid_orientations(hand_landmark_files: list[Path]) -> None:
    for path in hand_landmark_files:
        o = palm_orientation(load_hand_landmarks(path))
        n = np.array(o.normal_camera)
        assert np.linalg.norm(n) == pytest.approx(1.0)
        M = np.array(o.camera_R_palm)
        np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-9)
        assert np.linalg.det(M) == pytest.approx(1.0)
        assert np.allclose(M[:, 2], n, atol=0.5)  # z is the normal made orthogonal to x


@pytest.mark.parametrize("name", ["pointing_up", "thumb_up"])
def test_real_rotated_photo_changes_roll_by_the_image_rotation(hand_landmark_files: list[Path], name: str) -> None:
    folder = hand_landmark_files[0].parent
    upright = load_hand_landmarks(folder / f"{name}.json")
    rotated = load_hand_landmarks(folder / f"{name}_rotated.json")

    def in_plane(hand: HandLandmarks) -> float:
        d = hand.image_xyz[9] - hand.image_xyz[0]
        return math.atan2(d[1], d[0])

    turned = _wrap(in_plane(rotated) - in_plane(upright))
    assert abs(turned) > math.radians(60)  # the files really are rotated
    change = _wrap(palm_orientation(rotated).roll_rad - palm_orientation(upright).roll_rad)
    assert _wrap(change - turned) == pytest.approx(0.0, abs=math.radians(8))
