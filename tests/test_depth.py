"""Depth sampling at the wrist and back-projection to the camera frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.errors import InvalidInputError
from camteleop.perception.body import WristDetection
from camteleop.perception.depth import KNUCKLES, measure_wrist, sample_depth, wrist_depth_from_knuckles
from camteleop.types import HandLandmarks, Intrinsics, RGBDFrame

W, H = 64, 48


def _plane(z_m: float = 1.5) -> np.ndarray:
    return np.full((H, W), z_m, np.float32)


def _frame(depth: np.ndarray | None, intr: Intrinsics | None = None) -> RGBDFrame:
    intr = intr or Intrinsics(W, H, 60.0, 62.0, 31.5, 23.5)
    return RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, t_s=1.25, seq=7)


def _reference(depth: np.ndarray, col: int, row: int, window: int, lo: float, hi: float) -> float | None:
    """Slow, obvious version: loop over the clipped patch."""
    r = window // 2
    vals = [float(depth[y, x]) for y in range(row - r, row + r + 1) for x in range(col - r, col + r + 1)
            if 0 <= y < depth.shape[0] and 0 <= x < depth.shape[1]
            and np.isfinite(depth[y, x]) and lo <= depth[y, x] <= hi]
    return float(np.median(vals)) if vals else None


def test_constant_plane() -> None:
    assert sample_depth(_plane(1.5), 10.2, 20.7) == pytest.approx(1.5)


def test_holes_and_zeros_are_ignored() -> None:
    depth = _plane(2.0)
    depth[18:23, 8:13] = np.nan  # the whole 5x5 patch around (10, 20) ...
    depth[20, 10] = 1.0  # ... except three readings
    depth[19, 11] = 1.2
    depth[21, 9] = 1.4
    depth[18, 8] = 0.0  # a zero is "no data", not 0 m
    depth[18, 9] = np.inf
    assert sample_depth(depth, 10, 20) == pytest.approx(1.2)


def test_all_invalid_window_is_none_not_a_constant() -> None:
    depth = _plane(1.0)
    depth[15:26, 5:16] = np.nan
    depth[20, 10] = 0.0
    depth[19, 9] = 0.1  # below min_m
    depth[21, 11] = 9.0  # above max_m
    assert sample_depth(depth, 10, 20, min_m=0.2, max_m=6.0) is None
    assert sample_depth(np.full((H, W), np.nan, np.float32), 30, 20) is None
    assert sample_depth(np.zeros((H, W), np.float32), 30, 20) is None


def test_median_resists_outliers() -> None:
    rng = np.random.default_rng(0)
    depth = (1.0 + 0.002 * rng.standard_normal((H, W))).astype(np.float32)
    patch = depth[18:23, 8:13]
    patch.flat[[0, 3, 7, 12, 24]] = [0.25, 5.9, 0.3, 4.0, 5.5]  # 5 of 25 far off (background, edges)
    got = sample_depth(depth, 10, 20)
    assert got is not None and abs(got - 1.0) < 0.01
    assert abs(float(np.mean(patch)) - 1.0) > 0.1  # a mean would be ruined


@pytest.mark.parametrize(("u", "v"), [(0, 0), (W - 1, 0), (0, H - 1), (W - 1, H - 1), (W - 1, 20), (5, H - 1)])
def test_border_pixels_use_the_clipped_patch(u: int, v: int) -> None:
    rng = np.random.default_rng(u * 100 + v)
    depth = rng.uniform(0.5, 3.0, (H, W)).astype(np.float32)
    got = sample_depth(depth, u, v, window_px=5)
    assert got == pytest.approx(_reference(depth, u, v, 5, 0.2, 6.0))


@pytest.mark.parametrize(("u", "v"), [(-0.6, 10), (W - 0.4, 10), (10, -0.6), (10, H - 0.4), (-100, -100), (1e9, 5)])
def test_pixel_outside_the_image_is_none(u: float, v: float) -> None:
    assert sample_depth(_plane(), u, v) is None


def test_pixel_rounds_to_nearest() -> None:
    depth = np.full((H, W), np.nan, np.float32)
    depth[20, 11] = 1.7
    assert sample_depth(depth, 10.6, 19.6, window_px=1) == pytest.approx(1.7)
    assert sample_depth(depth, 10.4, 19.6, window_px=1) is None
    assert sample_depth(depth, -0.4, 0.3, window_px=1) is None  # rounds to (0, 0), inside, but no data


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), u=st.floats(-0.49, W - 0.51), v=st.floats(-0.49, H - 0.51),
       window=st.sampled_from([1, 3, 5, 7, 11]), hole_share=st.floats(0.0, 1.0))
def test_matches_a_slow_reference(seed: int, u: float, v: float, window: int, hole_share: float) -> None:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.0, 7.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < hole_share] = np.nan
    expected = _reference(depth, int(np.floor(u + 0.5)), int(np.floor(v + 0.5)), window, 0.2, 6.0)
    got = sample_depth(depth, u, v, window_px=window)
    if expected is None:
        assert got is None
    else:
        assert got == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("window", [0, -3, 4, 2, 5.0, True])
def test_bad_window_raises(window: object) -> None:
    with pytest.raises(InvalidInputError, match="odd"):
        sample_depth(_plane(), 10, 10, window_px=window)  # type: ignore[arg-type]


@pytest.mark.parametrize("depth", [np.zeros((H, W, 1), np.float32), np.zeros((H, W), np.uint16), np.zeros(5),
                                   [[1.0, 2.0]]])
def test_bad_depth_image_raises(depth: object) -> None:
    with pytest.raises(InvalidInputError, match="depth_m"):
        sample_depth(depth, 0, 0)  # type: ignore[arg-type]


def test_bad_pixel_or_range_raises() -> None:
    with pytest.raises(InvalidInputError, match="finite"):
        sample_depth(_plane(), float("nan"), 3)
    with pytest.raises(InvalidInputError, match="min_m"):
        sample_depth(_plane(), 3, 3, min_m=2.0, max_m=1.0)
    with pytest.raises(InvalidInputError, match="min_m"):
        sample_depth(_plane(), 3, 3, min_m=-1.0)


def test_measure_wrist_back_projects() -> None:
    frame = _frame(_plane(1.5))
    det = WristDetection(uv_px=(40.3, 12.8), visibility=0.9, side="right")
    m = measure_wrist(frame, det)
    assert m.t_s == 1.25 and m.source == "pose" and m.visibility == 0.9 and m.uv_px == (40.3, 12.8)
    assert m.depth_m == pytest.approx(1.5)
    assert m.p_camera is not None
    assert m.p_camera[2] == pytest.approx(1.5)
    assert m.p_camera[0] == pytest.approx((40.3 - 31.5) / 60.0 * 1.5)
    np.testing.assert_allclose(frame.intrinsics.project(np.array(m.p_camera)), det.uv_px, atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(u=st.floats(0, W - 1), v=st.floats(0, H - 1), z=st.floats(0.25, 5.5), fx=st.floats(20, 200),
       fy=st.floats(20, 200), cx=st.floats(0, W), cy=st.floats(0, H))
def test_round_trip_through_project(u: float, v: float, z: float, fx: float, fy: float, cx: float,
                                    cy: float) -> None:
    intr = Intrinsics(W, H, fx, fy, cx, cy)
    m = measure_wrist(_frame(_plane(z), intr), WristDetection((u, v), 1.0, "left"), source="hand")
    assert m.p_camera is not None and m.source == "hand"
    np.testing.assert_allclose(intr.project(np.array(m.p_camera)), (u, v), atol=1e-4)
    assert m.p_camera[2] == pytest.approx(z, rel=1e-6)


def test_measure_wrist_without_depth() -> None:
    det = WristDetection(uv_px=(10.0, 10.0), visibility=0.8, side="right")
    m = measure_wrist(_frame(None), det)
    assert m.depth_m is None and m.p_camera is None and m.uv_px == (10.0, 10.0)
    holes = _plane(1.0)
    holes[5:16, 5:16] = 0.0  # RGBDFrame turns zeros into NaN
    m = measure_wrist(_frame(holes), det)
    assert m.depth_m is None and m.p_camera is None
    outside = measure_wrist(_frame(_plane()), WristDetection((-5.0, 10.0), 0.8, "right"))
    assert outside.depth_m is None and outside.p_camera is None


def test_measure_wrist_validates() -> None:
    det = WristDetection(uv_px=(10.0, 10.0), visibility=0.8, side="right")
    with pytest.raises(InvalidInputError, match="source"):
        measure_wrist(_frame(_plane()), det, source="elbow")
    with pytest.raises(InvalidInputError, match="odd"):
        measure_wrist(_frame(None), det, window_px=4)


WRIST_PX = (20, 24)
KNUCKLE_PX = {5: (34, 19), 9: (35, 23), 13: (35, 27), 17: (34, 31)}
WRIST_JOINT_M = 1.46  # the wrist joint's true depth; its skin faces the camera 2.5 cm nearer


def _hand(knuckles_nearer_m: float = 0.05, world: bool = True) -> HandLandmarks:
    """A hand whose knuckles lie ``knuckles_nearer_m`` nearer the camera than its wrist (fingers towards it)."""
    uv = np.tile(np.array(WRIST_PX, float), (21, 1))
    z = np.zeros(21)
    for i, (u, v) in KNUCKLE_PX.items():
        uv[i] = (u, v)
        z[i] = -knuckles_nearer_m
    image_xyz = np.column_stack([uv[:, 0] / W, uv[:, 1] / H, np.zeros(21)])
    world_m = np.column_stack([(uv - uv.mean(axis=0)) * 0.01, z]) if world else None
    return HandLandmarks(image_xyz, world_m, "Right", 0.9, (W, H))


def _scene(wrist_skin_m: float, knuckle_skin_m: float) -> np.ndarray:
    depth = _plane(2.0)  # the operator's body behind the arm
    u, v = WRIST_PX
    depth[v - 4:v + 5, u - 8:u + 5] = wrist_skin_m  # what the camera sees at the wrist
    for ku, kv in KNUCKLE_PX.values():
        depth[kv - 2:kv + 3, ku - 2:ku + 3] = knuckle_skin_m
    return depth


def _wrist(depth: np.ndarray, hand: HandLandmarks | None) -> tuple[float, bool]:
    m = measure_wrist(_frame(depth), WristDetection(WRIST_PX, 0.9, "right"), surface_offset_m=0.025, hand=hand)
    assert m.p_camera is not None
    return m.p_camera[2], m.hidden_by_hand


def test_a_wrist_hidden_by_its_own_hand_takes_its_depth_from_the_knuckles() -> None:
    """Fingers towards the camera: the palm (1.38 m) hides the wrist; the knuckles (1.40 m) are in view."""
    knuckle_skin = WRIST_JOINT_M - 0.05 - 0.01
    depth = _scene(wrist_skin_m=1.38, knuckle_skin_m=knuckle_skin)
    assert wrist_depth_from_knuckles(depth, _hand()) == pytest.approx(WRIST_JOINT_M, abs=1e-6)
    z, hidden = _wrist(depth, _hand())
    assert hidden and z == pytest.approx(WRIST_JOINT_M, abs=1e-6)
    # Without the hand's landmarks the palm's depth is taken for the wrist's: 5.5 cm too near.
    z, hidden = _wrist(depth, None)
    assert not hidden and z == pytest.approx(1.38 + 0.025, abs=1e-6)
    z, hidden = _wrist(depth, _hand(world=False))
    assert not hidden and z == pytest.approx(1.405, abs=1e-6)


@pytest.mark.parametrize(("knuckle_skin_m", "case"), [
    (WRIST_JOINT_M - 0.05 - 0.01, "wrist in view: the knuckles agree with it"),
    (1.30, "the knuckles hidden behind the forearm: they read nearer, never a reason to move the wrist"),
    (2.0, "the knuckles' pixels on the body behind: further than a hand can hide"),
])
def test_a_wrist_in_view_keeps_its_own_depth(knuckle_skin_m: float, case: str) -> None:
    z, hidden = _wrist(_scene(wrist_skin_m=WRIST_JOINT_M - 0.025, knuckle_skin_m=knuckle_skin_m), _hand())
    assert not hidden, case
    assert z == pytest.approx(WRIST_JOINT_M, abs=1e-6), case


def test_knuckles_without_valid_depth_say_nothing() -> None:
    depth = _scene(wrist_skin_m=1.38, knuckle_skin_m=1.40)
    for i in KNUCKLES[1:]:
        u, v = KNUCKLE_PX[i]
        depth[v - 2:v + 3, u - 2:u + 3] = np.nan
    assert wrist_depth_from_knuckles(depth, _hand()) is None  # one knuckle is not enough
    assert _wrist(depth, _hand()) == (pytest.approx(1.405, abs=1e-6), False)


def test_only_the_hand_at_the_tracked_wrist_corrects_it() -> None:
    from camteleop.perception.pipeline import _same_wrist

    hand = _hand()  # its wrist landmark at WRIST_PX, in a 64 px wide image: within 3.2 px counts
    u, v = WRIST_PX
    assert _same_wrist(hand, WristDetection((u + 2.0, v - 1.0), 0.9, "right"))
    assert not _same_wrist(hand, WristDetection((u + 10.0, v), 0.9, "right"))  # the other arm's wrist
    assert not _same_wrist(None, WristDetection((u, v), 0.9, "right"))
