"""The manual-mode potential field: pull only inside the radius, the gain, frame consistency."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.config import ControlConfig
from camteleop.control.assist import PotentialFieldAssist, attraction_body
from camteleop.errors import ConfigError, InvalidInputError
from camteleop.geometry import Pose, rotation_from_rotvec

vec = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(np.array)


def test_full_gain_inside_the_radius() -> None:
    p = np.array([0.6, 0.0, 0.3])
    o = np.array([0.7, 0.1, 0.2])  # 0.17 m away
    np.testing.assert_allclose(attraction_body(p, o, 0.40, 0.2, taper_m=0.1), 0.2 * (o - p), atol=1e-12)
    np.testing.assert_allclose(attraction_body(p, o, 0.40, 0.5), 0.5 * (o - p), atol=1e-12)


def test_no_pull_at_or_beyond_the_radius() -> None:
    p = np.zeros(3)
    np.testing.assert_array_equal(attraction_body(p, [0.40, 0.0, 0.0], 0.40, 0.2), np.zeros(3))
    np.testing.assert_array_equal(attraction_body(p, [0.0, 0.3, 0.5], 0.40, 0.2), np.zeros(3))
    # hard edge (the original's behaviour): full pull just inside
    np.testing.assert_allclose(attraction_body(p, [0.399, 0.0, 0.0], 0.40, 0.2), [0.2 * 0.399, 0, 0])


def test_taper_is_continuous_and_monotone() -> None:
    p = np.zeros(3)
    ds = np.linspace(0.25, 0.45, 201)
    pulls = np.array([attraction_body(p, [d, 0.0, 0.0], 0.40, 0.2, taper_m=0.10)[0] for d in ds])
    assert pulls[ds <= 0.30] == pytest.approx(0.2 * ds[ds <= 0.30])  # full gain before the band
    assert np.all(pulls[ds >= 0.40] == 0.0)
    assert np.max(np.abs(np.diff(pulls))) < 0.004  # no jump anywhere (the hard edge jumps 0.08 m)
    in_band = (ds >= 0.30) & (ds <= 0.40)
    weight = pulls[in_band] / (0.2 * ds[in_band])  # the share of the full pull fades from 1 to 0
    assert weight[0] == pytest.approx(1.0) and weight[-1] == pytest.approx(0.0)
    assert np.all(np.diff(weight) <= 1e-12)


@settings(max_examples=80, deadline=None)
@given(p=vec, o=vec, rotvec=vec, shift=vec)
def test_same_pull_in_any_shared_frame(p: np.ndarray, o: np.ndarray, rotvec: np.ndarray, shift: np.ndarray) -> None:
    odom_T_body = Pose(rotation_from_rotvec(rotvec * 3.0), shift * 5.0)
    pull_body = attraction_body(p, o, 0.8, 0.3, 0.2)
    pull_odom = attraction_body(odom_T_body.apply(p), odom_T_body.apply(o), 0.8, 0.3, 0.2)
    np.testing.assert_allclose(pull_odom, odom_T_body.rotation @ pull_body, atol=1e-9)
    assert np.linalg.norm(pull_body) <= 0.3 * np.linalg.norm(o - p) + 1e-12


def test_mixing_frames_gives_a_different_answer() -> None:
    """The original used an odom object with a body target: a shifted odom origin changes the pull."""
    p_body, o_body = np.array([0.6, 0.0, 0.3]), np.array([0.75, 0.05, 0.25])
    odom_T_body = Pose(rotation_from_rotvec([0, 0, 0.5]), np.array([0.1, 0.05, 0.0]))
    right = attraction_body(p_body, o_body)
    wrong = attraction_body(p_body, odom_T_body.apply(o_body))
    assert np.linalg.norm(right - wrong) > 0.01


def test_apply_keeps_orientation_and_respects_enabled() -> None:
    target = Pose(rotation_from_rotvec([0.2, 0.1, 0.0]), np.array([0.6, 0.0, 0.3]))
    o = np.array([0.7, 0.0, 0.3])
    pulled, pull = PotentialFieldAssist(0.4, 0.2, 0.1).apply(target, o)
    np.testing.assert_allclose(pulled.translation, [0.62, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(pull, [0.02, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(pulled.rotation, target.rotation)
    same, none = PotentialFieldAssist(enabled=False).apply(target, o)
    assert same is target and not np.any(none)
    same, none = PotentialFieldAssist().apply(target, None)
    assert same is target and not np.any(none)
    assert PotentialFieldAssist.from_config(ControlConfig()).enabled is False  # off by default
    cfg = ControlConfig(assist_enabled=True, assist_gain=0.3, assist_radius_m=0.5)
    a = PotentialFieldAssist.from_config(cfg)
    assert (a.enabled, a.gain, a.radius_m) == (True, 0.3, 0.5)


def test_bad_inputs() -> None:
    with pytest.raises(InvalidInputError, match="p_object_body"):
        attraction_body([0, 0, 0], [0, float("nan"), 0])
    with pytest.raises(InvalidInputError, match="p_target_body"):
        attraction_body([0, 0], [0, 0, 0])
    with pytest.raises(ConfigError, match="assist_gain"):
        PotentialFieldAssist(gain=1.5)
    with pytest.raises(ConfigError, match="assist_taper_m"):
        PotentialFieldAssist(radius_m=0.2, taper_m=0.3)
    with pytest.raises(ConfigError, match="assist_taper_m"):
        ControlConfig(assist_radius_m=0.2, assist_taper_m=0.3)
