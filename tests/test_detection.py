from __future__ import annotations

import numpy as np
import pytest

from camteleop.autonomy.detection import Detection, Detector, SegmentationDetector
from camteleop.config import DetectionConfig, load_config
from camteleop.errors import ConfigError, InvalidInputError

H, W = 120, 160
CLASSES = {3: "bottle", 7: "cup", 9: "chips_can"}


def _color() -> np.ndarray:
    return np.zeros((H, W, 3), np.uint8)


def _labels() -> np.ndarray:
    labels = np.full((H, W), -1, np.int32)
    labels[10:40, 20:50] = 3  # bottle: 30 x 30 rectangle
    yy, xx = np.mgrid[:H, :W]
    labels[(yy - 80) ** 2 + (xx - 110) ** 2 <= 15 ** 2] = 7  # cup: disk of radius 15
    labels[100:110, 0:160] = 1  # the table (id not in the mapping): ignored
    return labels


def test_detection_validates_and_freezes() -> None:
    mask = np.zeros((4, 5), bool)
    det = Detection("cup", 41, (1, 2, 3, 4), 0.5, mask)
    mask[0, 0] = True
    assert not det.mask.any()  # copied
    assert not det.mask.flags.writeable
    assert det.box_xyxy_px == (1.0, 2.0, 3.0, 4.0) and det.area_px == 4.0 and det.center_px == (2.0, 3.0)
    with pytest.raises(InvalidInputError, match="confidence"):
        Detection("cup", 41, (1, 2, 3, 4), 1.5)
    with pytest.raises(InvalidInputError, match="confidence"):
        Detection("cup", 41, (1, 2, 3, 4), float("nan"))
    with pytest.raises(InvalidInputError, match="x0 <= x1"):
        Detection("cup", 41, (5, 2, 3, 4), 0.5)
    with pytest.raises(InvalidInputError, match="finite"):
        Detection("cup", 41, (0, 0, float("inf"), 4), 0.5)
    with pytest.raises(InvalidInputError, match="4"):
        Detection("cup", 41, (0, 0, 1), 0.5)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="bool"):
        Detection("cup", 41, (1, 2, 3, 4), 0.5, np.zeros((4, 5), np.uint8))
    with pytest.raises(InvalidInputError, match="class_name"):
        Detection("", 41, (1, 2, 3, 4), 0.5)


def test_boxes_and_masks_from_labels() -> None:
    labels = _labels()
    det = SegmentationDetector(CLASSES, min_pixels=20, confidence_noise=0.0)
    found = {d.class_name: d for d in det.detect_labels(_color(), labels)}
    assert set(found) == {"bottle", "cup"}  # chips_can is not in view, the table is not an object
    bottle, cup = found["bottle"], found["cup"]
    assert bottle.box_xyxy_px == (20.0, 10.0, 50.0, 40.0)
    assert cup.box_xyxy_px == (95.0, 65.0, 126.0, 96.0)
    np.testing.assert_array_equal(bottle.mask, labels == 3)
    np.testing.assert_array_equal(cup.mask, labels == 7)
    assert bottle.confidence == pytest.approx(0.9) and cup.confidence == pytest.approx(0.9)
    assert det.classes[bottle.class_id] == "bottle" and det.classes[cup.class_id] == "cup"


def test_occlusion_below_min_pixels_drops_the_object() -> None:
    labels = np.full((H, W), -1, np.int32)
    labels[20:60, 20:60] = 9  # chips can, 1600 px
    labels[20:60, 20:59] = 3  # a bottle in front leaves a 1-px column (40 px) of the can visible
    det = SegmentationDetector(CLASSES, min_pixels=50)
    names = [d.class_name for d in det.detect_labels(_color(), labels)]
    assert names == ["bottle"]
    labels[20:60, 20:60] = 9
    labels[20:60, 20:57] = 3  # now 3 columns (120 px) visible: detected, with the visible part as its mask
    found = {d.class_name: d for d in det.detect_labels(_color(), labels)}
    assert set(found) == {"bottle", "chips_can"}
    assert found["chips_can"].box_xyxy_px == (57.0, 20.0, 60.0, 60.0)
    assert int(found["chips_can"].mask.sum()) == 120


def test_instances_merge_ids_and_mujoco_two_channel_labels() -> None:
    labels = np.full((H, W, 2), -1, np.int32)
    labels[10:20, 10:30, 0] = 4  # body of a bottle
    labels[20:40, 15:25, 0] = 5  # its neck: another geom id of the same object
    labels[..., 1] = 5  # objtype channel (mjOBJ_GEOM)
    det = SegmentationDetector({4: "bottle", 5: "bottle"}, instances={4: 0, 5: 0}, min_pixels=10)
    (d,) = det.detect_labels(_color(), labels)
    assert d.box_xyxy_px == (10.0, 10.0, 30.0, 40.0)
    assert int(d.mask.sum()) == 200 + 200
    # Without the grouping, the two geoms are two detections.
    assert len(SegmentationDetector({4: "bottle", 5: "bottle"}, min_pixels=10).detect_labels(_color(), labels)) == 2
    with pytest.raises(InvalidInputError, match="different classes"):
        SegmentationDetector({4: "bottle", 5: "cup"}, instances={4: 0, 5: 0})


def test_bad_inputs_give_clear_errors() -> None:
    det = SegmentationDetector(CLASSES)
    with pytest.raises(InvalidInputError, match="detect_labels"):
        det.detect(_color())
    with pytest.raises(InvalidInputError, match="like the color image"):
        det.detect_labels(_color(), np.zeros((H, W + 1), np.int32))
    with pytest.raises(InvalidInputError, match="integer"):
        det.detect_labels(_color(), np.zeros((H, W), np.float32))
    with pytest.raises(InvalidInputError, match="uint8"):
        det.detect_labels(np.zeros((H, W), np.uint8), np.zeros((H, W), np.int32))
    with pytest.raises(InvalidInputError, match="non-empty"):
        SegmentationDetector({})
    with pytest.raises(InvalidInputError, match="miss_probability"):
        SegmentationDetector(CLASSES, miss_probability=1.5)
    with pytest.raises(InvalidInputError, match="false_positive_confidence"):
        SegmentationDetector(CLASSES, false_positive_confidence=(0.5, 0.2))
    with pytest.raises(InvalidInputError, match="background"):
        SegmentationDetector({-1: "cup"})


def test_miss_and_false_positive_rates_and_confidence_noise() -> None:
    det = SegmentationDetector(CLASSES, min_pixels=20, miss_probability=0.3, false_positive_probability=0.2,
                               false_positive_confidence=(0.05, 0.3), false_positive_classes=["cell phone"],
                               confidence_base=0.8, confidence_noise=0.05, seed=123)
    color, labels = _color(), _labels()
    frames = 600
    true_found = false_found = 0
    confs = []
    for _ in range(frames):
        for d in det.detect_labels(color, labels):
            if d.mask is None:
                false_found += 1
                assert d.class_name == "cell phone"
                assert 0.05 <= d.confidence <= 0.3
                x0, y0, x1, y1 = d.box_xyxy_px
                assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
            else:
                true_found += 1
                confs.append(d.confidence)
    assert 0.62 < true_found / (2 * frames) < 0.78  # expect 0.7
    assert 0.14 < false_found / frames < 0.26  # expect 0.2
    assert np.mean(confs) == pytest.approx(0.8, abs=0.01)
    assert np.std(confs) == pytest.approx(0.05, abs=0.01)
    assert "cell phone" in det.classes


def test_seed_makes_runs_reproducible() -> None:
    def run(seed: int) -> list[tuple[str, float]]:
        det = SegmentationDetector(CLASSES, min_pixels=20, miss_probability=0.5, false_positive_probability=0.5,
                                   seed=seed)
        return [(d.class_name, d.confidence) for _ in range(20) for d in det.detect_labels(_color(), _labels())]

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_results_sorted_by_confidence_and_context_manager() -> None:
    with SegmentationDetector(CLASSES, min_pixels=20, confidence_noise=0.2, seed=1) as det:
        assert isinstance(det, Detector)
        for _ in range(10):
            confs = [d.confidence for d in det.detect_labels(_color(), _labels())]
            assert confs == sorted(confs, reverse=True)
            assert all(0.01 <= c <= 1.0 for c in confs)


def test_config_section() -> None:
    cfg = load_config(overrides=["detection.miss_probability=0.25", "detection.allowed_classes=[cup]"])
    assert cfg.detection.miss_probability == 0.25
    assert cfg.detection.allowed_classes == ("cup",)
    det = SegmentationDetector.from_config(CLASSES, cfg.detection)
    assert det.miss_probability == 0.25
    with pytest.raises(ConfigError, match=r"detection\.miss_probability"):
        load_config(overrides=["detection.miss_probability=2"])
    with pytest.raises(ConfigError, match="min_depth_m"):
        DetectionConfig(min_depth_m=3.0, max_depth_m=2.0)
