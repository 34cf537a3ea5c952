from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.autonomy.detection import Detection, SegmentationDetector
from camteleop.autonomy.selection import (
    DEFAULT_ALLOWED_CLASSES,
    TargetSelector,
    locate_object,
    rank_targets,
    select_target,
)
from camteleop.config import DetectionConfig, load_config
from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose
from camteleop.types import Intrinsics

H, W = 120, 160
K = Intrinsics(W, H, 100.0, 100.0, 79.5, 59.5)
IDENTITY = Pose.identity()
TABLE_M = 1.5


def rect_mask(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


def det_from_mask(name: str, conf: float, mask: np.ndarray, with_mask: bool = True) -> Detection:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    box = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    return Detection(name, 0, box, conf, mask if with_mask else None)


def scene() -> tuple[np.ndarray, Detection, Detection]:
    """A closer, less confident bottle (0.5 m) and a farther, more confident cup (0.8 m), mirrored about the axis."""
    depth = np.full((H, W), TABLE_M, np.float32)
    near, far = rect_mask(50, 70, 30, 50), rect_mask(50, 70, 110, 130)
    depth[near], depth[far] = 0.5, 0.8
    return depth, det_from_mask("bottle", 0.6, near), det_from_mask("cup", 0.9, far)


def test_documented_rule_confidence_times_exp_distance() -> None:
    depth, near, far = scene()
    ranked = rank_targets([far, near], depth, K, IDENTITY, distance_scale_m=0.5)
    assert [t.detection.class_name for t in ranked] == ["bottle", "cup"]  # closer wins at the default scale
    for t in ranked:
        assert t.distance_m == pytest.approx(float(np.linalg.norm(t.p_camera)))
        assert t.score == pytest.approx(t.detection.confidence * math.exp(-t.distance_m / 0.5))
    d_near, d_far = ranked[0].distance_m, ranked[1].distance_m
    # Centroids 40 px (0.4 z at fx = 100) either side of the optical axis.
    assert d_near == pytest.approx(0.5 * math.hypot(1.0, 0.4)) and d_far == pytest.approx(0.8 * math.hypot(1.0, 0.4))
    # The farther cup needs exp((d_far - d_near) / scale) times the confidence: with scale 2 m it has enough.
    assert math.exp((d_far - d_near) / 2.0) < 0.9 / 0.6
    best = select_target([near, far], depth, K, IDENTITY, distance_scale_m=2.0)
    assert best is not None and best.detection.class_name == "cup"
    # Same rule through the config-driven selector.
    sel = TargetSelector(load_config(overrides=["detection.distance_scale_m=2.0"]).detection)
    chosen = sel.select([near, far], depth, K, IDENTITY)
    assert chosen is not None and chosen.detection.class_name == "cup"


def test_disallowed_class_and_low_confidence_are_ignored(caplog: pytest.LogCaptureFixture) -> None:
    depth, near, far = scene()
    person = det_from_mask("person", 0.99, rect_mask(10, 30, 70, 90))
    depth[10:30, 70:90] = 0.3  # closest and most confident, but not graspable
    with caplog.at_level(logging.DEBUG, logger="camteleop.autonomy.selection"):
        best = select_target([person, near, far], depth, K, IDENTITY)
    assert best is not None and best.detection.class_name == "bottle"
    assert "class not in the allowed list" in caplog.text
    assert select_target([person], depth, K, IDENTITY) is None
    assert select_target([person], depth, K, IDENTITY, allowed=["person"]) is not None
    weak = Detection("cup", 0, near.box_xyxy_px, 0.3, near.mask)
    assert select_target([weak], depth, K, IDENTITY, min_confidence=0.4) is None
    assert select_target([], depth, K, IDENTITY) is None
    assert {"bottle", "cup", "cell phone", "chips_can"} <= set(DEFAULT_ALLOWED_CLASSES)


def test_no_valid_depth_drops_the_candidate(caplog: pytest.LogCaptureFixture) -> None:
    depth, near, far = scene()
    depth[near.mask] = np.nan  # the sensor sees nothing on the bottle
    with caplog.at_level(logging.DEBUG, logger="camteleop.autonomy.selection"):
        best = select_target([near, far], depth, K, IDENTITY)
    assert best is not None and best.detection.class_name == "cup"
    assert "valid depth" in caplog.text
    depth[far.mask] = 0.0  # zeros are "no data" too
    with caplog.at_level(logging.DEBUG, logger="camteleop.autonomy.selection"):
        assert select_target([near, far], depth, K, IDENTITY) is None
    assert "no valid grasp target" in caplog.text
    assert locate_object(near, np.full((H, W), np.inf, np.float32), K) is None


def test_nan_holes_and_outliers_use_the_median_of_valid_depth() -> None:
    depth, near, _ = scene()
    rows, cols = np.nonzero(near.mask)
    rng = np.random.default_rng(0)
    idx = rng.permutation(rows.size)
    holes, spikes = idx[: rows.size // 2], idx[rows.size // 2: rows.size // 2 + 20]
    depth[rows[holes], cols[holes]] = np.nan  # half the object has no data
    depth[rows[spikes], cols[spikes]] = 9.0  # and some flying pixels beyond the valid range
    depth[rows[idx[-30:]], cols[idx[-30:]]] = 1.5  # edge pixels hitting the table
    p = locate_object(near, depth, K)
    assert p is not None
    assert p[2] == pytest.approx(0.5)
    # Back-projected at the mask centroid (array indices: rows 50..69 -> 59.5, cols 30..49 -> 39.5).
    np.testing.assert_allclose(p, K.deproject(39.5, 59.5, 0.5))
    assert locate_object(near, depth, K, min_depth_pixels=int(near.mask.sum())) is None


def test_box_without_mask_samples_its_centre() -> None:
    depth = np.full((H, W), TABLE_M, np.float32)
    yy, xx = np.mgrid[:H, :W]
    disk = (yy - 49.5) ** 2 + (xx - 59.5) ** 2 <= 20**2  # a round object inside a 40 x 40 box
    depth[disk] = 0.6
    det = Detection("cup", 41, (39.5, 29.5, 79.5, 69.5), 0.8)  # the disk's box, corners are table
    p = locate_object(det, depth, K)
    assert p is not None
    np.testing.assert_allclose(p, K.deproject(59.0, 49.0, 0.6))  # box centre (59.5, 49.5) -> index - 0.5
    # Sampling the whole box lets the table corners in, but the median still lands on the object.
    p_full = locate_object(det, depth, K, box_keep_fraction=1.0)
    assert p_full is not None and p_full[2] == pytest.approx(0.6)
    tiny = Detection("cup", 41, (10.0, 10.0, 10.0, 10.0), 0.8)  # a degenerate box samples one pixel
    assert locate_object(tiny, depth, K, min_depth_pixels=1) is not None


def test_body_frame_transform_and_reference_point() -> None:
    depth, near, far = scene()
    # A camera at (0.5, 0, 0.3) in the body frame looking forward: optical z = body x, x = -y, y = -z.
    body_T_camera = Pose(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.5, 0.0, 0.3])
    t = select_target([near, far], depth, K, body_T_camera)
    assert t is not None
    x, y, z = t.p_camera
    np.testing.assert_allclose(t.p_body, (z + 0.5, -x, -y + 0.3))
    np.testing.assert_allclose(t.p_body, body_T_camera.apply(t.p_camera))
    # Distances from a reference point next to the far cup make the cup the target.
    cup = rank_targets([far], depth, K, body_T_camera)[0]
    p_ref = np.asarray(cup.p_body) + np.array([0.0, 0.0, 0.05])
    t2 = select_target([near, far], depth, K, body_T_camera, p_reference_body=p_ref)
    assert t2 is not None and t2.detection.class_name == "cup"
    assert t2.distance_m == pytest.approx(0.05)
    assert select_target([near, far], depth, K, body_T_camera, max_distance_m=0.3) is None


def test_bad_inputs() -> None:
    depth, near, _ = scene()
    with pytest.raises(InvalidInputError, match="intrinsics"):
        select_target([near], depth[:, :-1], K, IDENTITY)
    with pytest.raises(InvalidInputError, match="float"):
        select_target([near], (depth * 1000).astype(np.uint16), K, IDENTITY)
    small = Detection("cup", 0, (0, 0, 2, 2), 0.9, np.ones((4, 4), bool))
    with pytest.raises(InvalidInputError, match="mask"):
        select_target([small], depth, K, IDENTITY)
    with pytest.raises(InvalidInputError, match="p_reference_body"):
        select_target([near], depth, K, IDENTITY, p_reference_body=[0.0, float("nan"), 0.0])
    with pytest.raises(InvalidInputError, match="distance_scale_m"):
        select_target([near], depth, K, IDENTITY, distance_scale_m=0.0)
    with pytest.raises(InvalidInputError, match="min_depth_pixels"):
        select_target([near], depth, K, IDENTITY, min_depth_pixels=0)
    with pytest.raises(InvalidInputError, match="box_keep_fraction"):
        select_target([near], depth, K, IDENTITY, box_keep_fraction=0.0)


def test_end_to_end_with_the_segmentation_detector() -> None:
    """Labels and depth of one synthetic view: detector -> selector picks the nearest of equal-confidence objects."""
    labels = np.full((H, W), -1, np.int32)
    depth = np.full((H, W), TABLE_M, np.float32)
    for obj_id, (c0, z) in enumerate([(20, 0.9), (70, 0.55), (120, 0.7)]):
        labels[40:80, c0:c0 + 25] = obj_id
        depth[40:80, c0:c0 + 25] = z
    det = SegmentationDetector({0: "chips_can", 1: "bottle", 2: "cup"}, confidence_noise=0.0)
    detections = det.detect_labels(np.zeros((H, W, 3), np.uint8), labels)
    assert len(detections) == 3
    t = TargetSelector(DetectionConfig()).select(detections, depth, K, IDENTITY)
    assert t is not None and t.detection.class_name == "bottle"
    assert t.p_camera[2] == pytest.approx(0.55)


@settings(max_examples=60, deadline=None)
@given(z_a=st.floats(0.2, 1.9), z_b=st.floats(0.2, 1.9), conf_a=st.floats(0.4, 1.0), conf_b=st.floats(0.4, 1.0))
def test_closer_or_more_confident_always_wins(z_a: float, z_b: float, conf_a: float, conf_b: float) -> None:
    """With the two objects mirrored about the optical axis, the rule's monotonicity is checkable directly."""
    depth = np.full((H, W), np.nan, np.float32)
    ma, mb = rect_mask(50, 70, 30, 50), rect_mask(50, 70, 110, 130)
    depth[ma], depth[mb] = z_a, z_b
    z_a, z_b = float(np.float32(z_a)), float(np.float32(z_b))  # what the float32 depth image holds
    a, b = det_from_mask("bottle", conf_a, ma), det_from_mask("cup", conf_b, mb)
    t = select_target([a, b], depth, K, IDENTITY, max_distance_m=10.0)
    assert t is not None
    winner = t.detection.class_name
    if z_a <= z_b and conf_a >= conf_b and (z_a, conf_a) != (z_b, conf_b):
        assert winner == "bottle"
    if z_b <= z_a and conf_b >= conf_a and (z_a, conf_a) != (z_b, conf_b):
        assert winner == "cup"
    other = rank_targets([a, b], depth, K, IDENTITY, max_distance_m=10.0)[1]
    assert t.score >= other.score
