"""Marker-frame wrist -> body-frame hand target: known values, axis maps, clutch, roll composition."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.config import ControlConfig, load_config
from camteleop.control.mapping import (
    DEFAULT_OFFSET_M,
    DEFAULT_SCALE,
    TABLE_AXIS_MAP,
    AbsoluteMapping,
    ClutchMapping,
    MappingNotEngagedError,
    axis_matrix,
    mapping_from_config,
    roll_from_quat_xyzw,
)
from camteleop.errors import ConfigError, InvalidInputError
from camteleop.geometry import Pose, matrix_from_quat_xyzw, rotation_angle_rad, rotation_from_rotvec
from camteleop.virtual.scene import SceneConfig


def paper_quat(phi: float) -> tuple[float, float, float, float]:
    return (-math.sin(phi / 2.0), 0.0, 0.0, math.cos(phi / 2.0))


def test_defaults_are_the_papers_numbers() -> None:
    cfg = ControlConfig()
    assert cfg.scale == pytest.approx(984.0 / 650.0)
    assert cfg.offset_m == pytest.approx((0.292, 0.0, 0.188))
    assert abs(DEFAULT_SCALE - 1.513846) < 1e-6


def test_absolute_default_known_values() -> None:
    m = AbsoluteMapping()
    # The marker origin is the operator's shoulder: it maps onto the Spot shoulder.
    np.testing.assert_allclose(m.target((0.0, 0.0, 0.0), None, 0.0).translation, DEFAULT_OFFSET_M)
    s = 984.0 / 650.0
    p = m.target((0.1, 0.2, 0.3), None, 0.0).translation
    # default map ("z", "x", "y"): body x = marker z, body y = marker x, body z = marker y
    np.testing.assert_allclose(p, [0.292 + s * 0.3, s * 0.1, 0.188 + s * 0.2], atol=1e-12)


def test_custom_axis_map_scale_offset() -> None:
    m = AbsoluteMapping(axis_map=("-y", "x", "z"), scale=2.0, offset_m=(1.0, 2.0, 3.0))
    p = m.target((0.1, 0.2, 0.3), None, 0.0).translation
    np.testing.assert_allclose(p, [1.0 - 0.4, 2.0 + 0.2, 3.0 + 0.6], atol=1e-12)


def test_default_axis_map_matches_a_board_facing_the_camera() -> None:
    """With the virtual scene's board (facing the camera and the operator), the operator's motions map sensibly."""
    camera_T_marker = SceneConfig().camera_T_marker
    marker_T_camera = camera_T_marker.inverse()
    m = AbsoluteMapping()
    p0_camera = camera_T_marker.apply([0.3, 0.3, 0.1])

    def body_shift(d_camera: list[float]) -> np.ndarray:
        a = m.target(marker_T_camera.apply(p0_camera), None, 0.0).translation
        b = m.target(marker_T_camera.apply(p0_camera + np.array(d_camera)), None, 0.0).translation
        return (b - a) / np.linalg.norm(b - a)

    # Reaching towards the camera (the operator's forward) drives the robot forward ...
    assert body_shift([0.0, 0.0, -0.1])[0] > 0.8
    # ... the operator's left (image right for a person facing the camera) is the robot's left ...
    assert body_shift([0.1, 0.0, 0.0])[1] > 0.8
    # ... and up in the image is up.
    assert body_shift([0.0, -0.1, 0.0])[2] > 0.8


def test_axis_matrix_signed_permutations() -> None:
    a = axis_matrix(("-y", "x", "+z"))
    np.testing.assert_array_equal(a, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.linalg.det(axis_matrix(("z", "x", "y"))) == pytest.approx(1.0)
    assert np.linalg.det(axis_matrix(TABLE_AXIS_MAP)) == pytest.approx(1.0)
    assert np.linalg.det(axis_matrix(("x", "y", "-z"))) == pytest.approx(-1.0)  # mirrored maps are allowed


@pytest.mark.parametrize("bad", [("x", "x", "z"), ("x", "-x", "z"), ("x", "y"), ("x", "w", "z"), ("x", "--y", "z"),
                                 ("x", "y", "z", "x"), ("x", 1, "z"), "xyz"])
def test_invalid_axis_maps_name_the_field(bad: object) -> None:
    with pytest.raises(ConfigError, match="axis_map"):
        axis_matrix(bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="axis_map"):
        AbsoluteMapping(axis_map=bad)  # type: ignore[arg-type]


def test_invalid_axis_map_in_config_names_the_dotted_field() -> None:
    with pytest.raises(ConfigError, match=r"control\.axis_map"):
        load_config(overrides=["control.axis_map=[x, x, z]"])
    with pytest.raises(ConfigError, match=r"control\.axis_map"):
        load_config(overrides=["control.axis_map=[x, y]"])
    with pytest.raises(ConfigError, match="axis_map"):
        ControlConfig(axis_map=("x", "q", "z"))
    assert load_config(overrides=["control.axis_map=[y, -x, z]"]).control.axis_map == ("y", "-x", "z")


def test_bad_parameters_and_inputs() -> None:
    with pytest.raises(ConfigError, match="scale"):
        AbsoluteMapping(scale=0.0)
    with pytest.raises(ConfigError, match="scale"):
        AbsoluteMapping(scale=float("nan"))
    with pytest.raises(ConfigError, match="offset_m"):
        AbsoluteMapping(offset_m=(0.0, float("inf"), 0.0))
    with pytest.raises(ConfigError, match="roll_limit_deg"):
        AbsoluteMapping(roll_limit_deg=270.0)
    m = AbsoluteMapping()
    with pytest.raises(InvalidInputError, match="p_wrist_marker"):
        m.target((0.0, float("nan"), 0.0), None, 0.0)
    with pytest.raises(InvalidInputError, match="p_wrist_marker"):
        m.target((0.0, 0.0), None, 0.0)
    with pytest.raises(InvalidInputError, match="roll_quat_xyzw"):
        m.target((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0.0)
    with pytest.raises(InvalidInputError, match="t_s"):
        m.target((0.0, 0.0, 0.0), None, float("nan"))


def test_clutch_anchors_and_reanchors() -> None:
    m = ClutchMapping(scale=2.0)
    assert not m.engaged
    with pytest.raises(MappingNotEngagedError):
        m.target((0.0, 0.0, 0.0), None, 0.0)
    hand0 = Pose(rotation_from_rotvec([0.0, 0.3, 0.0]), np.array([0.6, -0.1, 0.3]))
    p0 = np.array([0.4, 0.3, 0.1])
    m.engage(p0, hand0)
    assert m.engaged
    np.testing.assert_allclose(m.target(p0, None, 0.0).translation, hand0.translation, atol=1e-12)
    d = np.array([0.01, 0.02, 0.05])
    # body x = marker z, y = marker x, z = marker y, times the scale
    np.testing.assert_allclose(m.target(p0 + d, None, 0.1).translation,
                               hand0.translation + 2.0 * np.array([0.05, 0.01, 0.02]), atol=1e-12)
    # Re-engage with the wrist elsewhere and the hand elsewhere: the new pair is the new anchor.
    p1 = np.array([0.1, 0.0, 0.5])
    hand1 = Pose(np.eye(3), np.array([0.8, 0.2, 0.5]))
    m.engage(p1, hand1)
    np.testing.assert_allclose(m.target(p1, None, 0.2).translation, hand1.translation, atol=1e-12)
    m.reset()
    assert not m.engaged


@settings(max_examples=60, deadline=None)
@given(phi=st.floats(-3.1, 3.1), pitch=st.floats(-60.0, 60.0), yaw=st.floats(-90.0, 90.0))
def test_roll_keeps_the_hand_x_axis_and_has_angle_abs_phi(phi: float, pitch: float, yaw: float) -> None:
    m = AbsoluteMapping(nominal_rpy_deg=(0.0, pitch, yaw))
    nominal = m.target((0.2, 0.2, 0.2), (0.0, 0.0, 0.0, 1.0), 0.0).rotation
    rolled = m.target((0.2, 0.2, 0.2), paper_quat(phi), 0.0).rotation
    np.testing.assert_allclose(rolled[:, 0], nominal[:, 0], atol=1e-9)
    assert rotation_angle_rad(nominal, rolled) == pytest.approx(abs(phi), abs=1e-6)
    # It is exactly the paper's quaternion applied about the hand's own x axis.
    np.testing.assert_allclose(rolled, nominal @ matrix_from_quat_xyzw(paper_quat(phi)), atol=1e-9)


def test_nominal_identity_reproduces_the_papers_quaternion() -> None:
    m = AbsoluteMapping()
    q = m.target((0.0, 0.0, 0.0), paper_quat(0.7), 0.0).quat_xyzw
    np.testing.assert_allclose(q, paper_quat(0.7), atol=1e-9)
    # Positive nominal pitch tips the gripper (hand x axis) down.
    down = AbsoluteMapping(nominal_rpy_deg=(0.0, 30.0, 0.0)).target((0.0, 0.0, 0.0), None, 0.0).rotation[:, 0]
    np.testing.assert_allclose(down, [math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))], atol=1e-9)


def test_roll_none_keeps_the_last_roll_until_reset() -> None:
    m = AbsoluteMapping()
    assert rotation_angle_rad(np.eye(3), m.target((0, 0, 0), None, 0.0).rotation) == pytest.approx(0.0)
    m.target((0, 0, 0), paper_quat(0.5), 0.1)
    held = m.target((0, 0, 0), None, 0.2).rotation
    assert rotation_angle_rad(np.eye(3), held) == pytest.approx(0.5)
    assert m.roll_rad == pytest.approx(0.5)
    m.reset()
    assert rotation_angle_rad(np.eye(3), m.target((0, 0, 0), None, 0.3).rotation) == pytest.approx(0.0)


def test_roll_gain_and_limit() -> None:
    half = AbsoluteMapping(roll_gain=0.5)
    assert rotation_angle_rad(np.eye(3), half.target((0, 0, 0), paper_quat(1.0), 0.0).rotation) == \
        pytest.approx(0.5)
    limited = AbsoluteMapping(roll_limit_deg=30.0)
    limited.target((0, 0, 0), paper_quat(-1.2), 0.0)
    assert limited.roll_rad == pytest.approx(-math.radians(30.0))
    off = AbsoluteMapping(roll_gain=0.0)
    assert rotation_angle_rad(np.eye(3), off.target((0, 0, 0), paper_quat(1.0), 0.0).rotation) == \
        pytest.approx(0.0, abs=1e-9)


@given(phi=st.floats(-3.14, 3.14))
def test_roll_from_quat_round_trip(phi: float) -> None:
    assert roll_from_quat_xyzw(paper_quat(phi)) == pytest.approx(phi, abs=1e-9)
    # sign of the quaternion does not matter
    assert roll_from_quat_xyzw([-v for v in paper_quat(phi)]) == pytest.approx(phi, abs=1e-9)


def test_mapping_from_config() -> None:
    assert isinstance(mapping_from_config(ControlConfig()), AbsoluteMapping)
    clutch = mapping_from_config(ControlConfig(mapping="clutch", scale=1.0))
    assert isinstance(clutch, ClutchMapping)
    assert clutch.scale == 1.0
    with pytest.raises(ConfigError, match="mapping"):
        ControlConfig(mapping="magic")
