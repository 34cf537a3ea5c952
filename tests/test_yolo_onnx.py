"""YoloOnnxDetector against real ONNX graphs built here (onnx.helper) and run by onnxruntime.

No YOLO weights can be downloaded here, so the graphs output known YOLO-shaped tensors: a constant
prediction plus a term computed from the input image (which proves the letterboxed input reaches the model).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.autonomy.yolo_onnx import (
    COCO_CLASS_NAMES,
    Letterbox,
    YoloOnnxDetector,
    box_iou,
    nms,
    preprocess,
)
from camteleop.config import DetectionConfig
from camteleop.errors import CamTeleopError, ConfigError, InvalidInputError

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

BOTTLE, CUP, CELL_PHONE, PERSON = 39, 41, 67, 0


def make_model(path: Path, pred: np.ndarray, *, input_shape: list[int | str] | None = None,
               input_term: np.ndarray | None = None, pixel: tuple[int, int, int] = (0, 0, 0),
               metadata: dict[str, str] | None = None) -> Path:
    """An ONNX model: output = pred + input_term * images[0, channel, row, col] (``pixel``).

    ``images`` is (1, 3, 640, 640) float32 unless ``input_shape`` says otherwise.
    """
    pred = pred.astype(np.float32)
    term = np.zeros_like(pred) if input_term is None else input_term.astype(np.float32)
    shape = input_shape if input_shape is not None else [1, 3, 640, 640]
    c, r, col = pixel

    def const(name: str, value: np.ndarray) -> onnx.NodeProto:
        return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(value, name + "_value"))

    nodes = [
        const("pred", pred),
        const("term", term),
        const("starts", np.array([0, c, r, col], np.int64)),
        const("ends", np.array([1, c + 1, r + 1, col + 1], np.int64)),
        const("one", np.array([1], np.int64)),
        helper.make_node("Slice", ["images", "starts", "ends"], ["px4"]),
        helper.make_node("Reshape", ["px4", "one"], ["px"]),
        helper.make_node("Mul", ["term", "px"], ["scaled"]),
        helper.make_node("Add", ["pred", "scaled"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes, "fake_yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(pred.shape))])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


# Original image 800 x 360 (W x H): letterbox scale 640 / 800 = 0.8 -> 640 x 288, top pad (640 - 288) / 2 = 176.
IMG_W, IMG_H, SCALE, PAD_Y = 800, 360, 0.8, 176
# (class id, confidence, box in original pixels)
BOXES = [
    (BOTTLE, 0.90, (100, 50, 200, 250)),
    (BOTTLE, 0.80, (105, 55, 205, 255)),  # duplicate of the first: suppressed by NMS
    (CUP, 0.70, (102, 52, 202, 252)),  # overlaps the bottle but another class: kept
    (CELL_PHONE, 0.20, (500, 100, 600, 150)),  # below conf_threshold 0.25
    (BOTTLE, 0.60, (600, 200, 700, 300)),
    (PERSON, 0.50, (750, 300, 850, 400)),  # reaches past the image: clipped to (750, 300, 800, 360)
]
EXPECTED = [
    (BOTTLE, 0.90, (100, 50, 200, 250)),
    (CUP, 0.70, (102, 52, 202, 252)),
    (BOTTLE, 0.60, (600, 200, 700, 300)),
    (PERSON, 0.50, (750, 300, 800, 360)),
]


def yolo_output(boxes: list[tuple[int, float, tuple[float, float, float, float]]], n: int = 20,
                num_classes: int = 80) -> np.ndarray:
    """A (1, 4 + nc, n) YOLO11 output with the given boxes (original pixels) mapped into the 640 input."""
    out = np.zeros((1, 4 + num_classes, n), np.float32)
    for j, (cls, conf, (x0, y0, x1, y1)) in enumerate(boxes):
        ix0, iy0, ix1, iy1 = x0 * SCALE, y0 * SCALE + PAD_Y, x1 * SCALE, y1 * SCALE + PAD_Y
        out[0, :4, j] = [(ix0 + ix1) / 2, (iy0 + iy1) / 2, ix1 - ix0, iy1 - iy0]
        out[0, 4 + cls, j] = conf
        out[0, 4 + (cls + 1) % num_classes, j] = conf / 3  # a weaker second class: argmax must ignore it
    return out


def image() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (IMG_H, IMG_W, 3), dtype=np.uint8)


def check(dets: list, expected: list) -> None:
    assert [(d.class_id, d.class_name) for d in dets] == [(c, COCO_CLASS_NAMES[c]) for c, _, _ in expected]
    for d, (_, conf, box) in zip(dets, expected, strict=True):
        assert d.confidence == pytest.approx(conf, abs=1e-6)
        np.testing.assert_allclose(d.box_xyxy_px, box, atol=1e-3)
        assert d.mask is None


def test_decodes_thresholds_nms_and_undoes_the_letterbox(tmp_path: Path) -> None:
    path = make_model(tmp_path / "yolo.onnx", yolo_output(BOXES))
    with YoloOnnxDetector(path) as det:
        dets = det.detect(image())
    check(dets, EXPECTED)
    assert COCO_CLASS_NAMES[BOTTLE] == "bottle" and COCO_CLASS_NAMES[CUP] == "cup"
    assert COCO_CLASS_NAMES[CELL_PHONE] == "cell phone" and len(COCO_CLASS_NAMES) == 80


def test_transposed_layout(tmp_path: Path) -> None:
    path = make_model(tmp_path / "yolo_t.onnx", yolo_output(BOXES).transpose(0, 2, 1).copy())
    check(YoloOnnxDetector(path).detect(image()), EXPECTED)


def test_thresholds_are_configurable(tmp_path: Path) -> None:
    path = make_model(tmp_path / "yolo.onnx", yolo_output(BOXES))
    # conf 0.1 lets the cell phone in; IoU 0.99 keeps the duplicate bottle (IoU of the pair is 0.86).
    dets = YoloOnnxDetector(path, conf_threshold=0.1, iou_threshold=0.99).detect(image())
    assert [(d.class_id, round(d.confidence, 2)) for d in dets] == [
        (BOTTLE, 0.9), (BOTTLE, 0.8), (CUP, 0.7), (BOTTLE, 0.6), (PERSON, 0.5), (CELL_PHONE, 0.2)]
    assert len(YoloOnnxDetector(path, conf_threshold=0.65).detect(image())) == 2


@pytest.mark.parametrize(("pixel", "expected"), [
    ((0, 320, 320), 1.0),  # red channel inside the picture (rows 176..463 of the input)
    ((2, 320, 320), None),  # blue channel there: 0 -> below the threshold
    ((1, 100, 320), 114 / 255),  # the grey top padding
    ((0, 500, 10), 114 / 255),  # the grey bottom padding
])
def test_input_image_reaches_the_model(tmp_path: Path, pixel: tuple[int, int, int], expected: float | None) -> None:
    # One cup whose confidence is one pixel of the network input, for a pure red original image.
    pred = yolo_output([(CUP, 0.0, (300, 100, 400, 200))])
    term = np.zeros_like(pred)
    term[0, 4 + CUP, 0] = 1.0
    path = make_model(tmp_path / "pixel.onnx", pred, input_term=term, pixel=pixel)
    red = np.zeros((IMG_H, IMG_W, 3), np.uint8)
    red[..., 0] = 255
    dets = YoloOnnxDetector(path).detect(red)
    if expected is None:
        assert dets == []
    else:
        (d,) = dets
        assert d.class_name == "cup"
        assert d.confidence == pytest.approx(expected, abs=1e-6)


def test_custom_classes_from_metadata_and_dynamic_input(tmp_path: Path) -> None:
    out = np.zeros((1, 6, 4), np.float32)
    out[0, :, 0] = [160, 160, 64, 64, 0.1, 0.8]  # class 1 in the middle of the 320 input
    path = make_model(tmp_path / "custom.onnx", out, input_shape=["batch", 3, "height", "width"],
                      metadata={"names": "{0: 'chips_can', 1: 'bottle'}"})
    det = YoloOnnxDetector(path, input_size=320)
    assert det.class_names == ("chips_can", "bottle")
    (d,) = det.detect(np.zeros((320, 320, 3), np.uint8))
    assert (d.class_name, d.class_id) == ("bottle", 1)
    np.testing.assert_allclose(d.box_xyxy_px, (128, 128, 192, 192), atol=1e-4)
    # Explicit names win over the metadata; the wrong number of names is a clear error at detect time.
    assert YoloOnnxDetector(path, class_names=["a", "b"], input_size=320).detect(
        np.zeros((320, 320, 3), np.uint8))[0].class_name == "b"
    with pytest.raises(InvalidInputError, match=r"expected \(1, 7, N\) or \(1, N, 7\)"):
        YoloOnnxDetector(path, class_names=["a", "b", "c"], input_size=320).detect(np.zeros((32, 32, 3), np.uint8))


def test_malformed_output_shapes(tmp_path: Path) -> None:
    bad = make_model(tmp_path / "bad.onnx", np.zeros((1, 85, 30), np.float32))  # e.g. a YOLOv5 head
    with pytest.raises(InvalidInputError, match="YOLO output has shape"):
        YoloOnnxDetector(bad).detect(image())
    flat = make_model(tmp_path / "flat.onnx", np.zeros((84, 30), np.float32))
    with pytest.raises(InvalidInputError, match="detection"):
        YoloOnnxDetector(flat).detect(image())


def test_missing_bad_and_mismatched_models(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=re.escape("yolo export model=yolo11n.pt format=onnx")):
        YoloOnnxDetector(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(InvalidInputError, match="cannot load ONNX model"):
        YoloOnnxDetector(junk)
    path = make_model(tmp_path / "fixed320.onnx", np.zeros((1, 84, 5)), input_shape=[1, 3, 320, 320])
    with pytest.raises(InvalidInputError, match="input_size"):
        YoloOnnxDetector(path)  # default input_size=640
    with pytest.raises(ConfigError, match="not available"):
        YoloOnnxDetector(path, input_size=320, providers=["NoSuchExecutionProvider"])
    with pytest.raises(ConfigError, match="multiple of 32"):
        YoloOnnxDetector(path, input_size=300)
    with pytest.raises(ConfigError, match="conf_threshold"):
        YoloOnnxDetector(path, input_size=320, conf_threshold=1.5)
    with pytest.raises(ConfigError, match="model_path"):
        YoloOnnxDetector.from_config(DetectionConfig())
    det = YoloOnnxDetector.from_config(DetectionConfig(model_path=str(path), input_size=320))
    with pytest.raises(InvalidInputError, match="uint8"):
        det.detect(np.zeros((10, 10, 3), np.float32))  # type: ignore[arg-type]
    det.close()
    with pytest.raises(CamTeleopError, match="closed"):
        det.detect(np.zeros((10, 10, 3), np.uint8))


def test_preprocess_letterbox_rgb_and_scale() -> None:
    img = np.zeros((IMG_H, IMG_W, 3), np.uint8)
    img[..., 0] = 255  # pure red
    blob, box = preprocess(img, 640)
    assert blob.shape == (1, 3, 640, 640) and blob.dtype == np.float32
    assert (box.scale_x, box.scale_y, box.pad_x_px, box.pad_y_px) == (SCALE, SCALE, 0, PAD_Y)
    np.testing.assert_allclose(blob[0, :, :PAD_Y], 114 / 255, atol=1e-6)  # top pad
    np.testing.assert_allclose(blob[0, :, PAD_Y + 288:], 114 / 255, atol=1e-6)  # bottom pad
    np.testing.assert_allclose(blob[0, 0, PAD_Y:PAD_Y + 288], 1.0)  # red channel first
    np.testing.assert_allclose(blob[0, 1:, PAD_Y:PAD_Y + 288], 0.0)


@pytest.mark.parametrize("size", [(800, 360), (300, 480), (333, 500), (640, 640), (1280, 720)])
def test_letterboxed_rectangle_maps_back(size: tuple[int, int]) -> None:
    """A white rectangle found in the letterboxed image maps back onto the original one."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    x0, y0, x1, y1 = w // 5, h // 4, w // 2, (3 * h) // 4
    img[y0:y1, x0:x1] = 255
    blob, box = preprocess(img, 640)
    white = blob[0, 0] > 0.5
    rows, cols = np.flatnonzero(white.any(axis=1)), np.flatnonzero(white.any(axis=0))
    found = box.to_original([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1])[0]
    tol = 1.0 / min(box.scale_x, box.scale_y) + 0.5  # one input pixel of resampling blur
    np.testing.assert_allclose(found, (x0, y0, x1, y1), atol=tol)


@settings(max_examples=100, deadline=None)
@given(w=st.integers(16, 4000), h=st.integers(16, 4000), size=st.sampled_from([320, 480, 640, 1280]),
       fx=st.lists(st.floats(0, 1), min_size=4, max_size=4))
def test_letterbox_round_trip(w: int, h: int, size: int, fx: list[float]) -> None:
    box = Letterbox.fit(w, h, size)
    new_w, new_h = box.resized_size
    assert 1 <= new_w <= size and 1 <= new_h <= size and (new_w == size or new_h == size)
    r = min(size / w, size / h)  # aspect kept: each side within half a pixel of the exact scaling
    assert abs(new_w - w * r) <= 0.5 + 1e-9 and abs(new_h - h * r) <= 0.5 + 1e-9
    assert box.pad_x_px == (size - new_w) // 2 and box.pad_y_px == (size - new_h) // 2
    b = np.array([min(fx[0], fx[1]) * w, min(fx[2], fx[3]) * h, max(fx[0], fx[1]) * w, max(fx[2], fx[3]) * h])
    b_in = box.to_input(b)[0]
    assert np.all(b_in[[0, 2]] >= box.pad_x_px - 1e-9) and np.all(b_in[[0, 2]] <= box.pad_x_px + new_w + 1e-9)
    assert np.all(b_in[[1, 3]] >= box.pad_y_px - 1e-9) and np.all(b_in[[1, 3]] <= box.pad_y_px + new_h + 1e-9)
    np.testing.assert_allclose(box.to_original(b_in)[0], b, atol=1.0)
    np.testing.assert_allclose(box.to_original(b_in)[0], b, atol=1e-6 * max(w, h))


boxes_st = st.lists(
    st.tuples(st.floats(0, 100), st.floats(0, 100), st.floats(0, 60), st.floats(0, 60), st.floats(0, 1),
              st.integers(0, 2)),
    max_size=40)


@settings(max_examples=100, deadline=None)
@given(rows=boxes_st, thr=st.floats(0.0, 1.0))
def test_nms_properties(rows: list[tuple[float, ...]], thr: float) -> None:
    boxes = np.array([[x, y, x + bw, y + bh] for x, y, bw, bh, _, _ in rows]).reshape(-1, 4)
    scores = np.array([r[4] for r in rows])
    classes = np.array([r[5] for r in rows], dtype=np.int64)
    kept = nms(boxes, scores, thr, classes)
    assert len(set(kept.tolist())) == len(kept)
    assert np.all(np.diff(scores[kept]) <= 0)  # best first
    for a in kept:  # no two kept boxes of one class overlap more than the threshold
        same = kept[(classes[kept] == classes[a]) & (kept != a)]
        assert np.all(box_iou(boxes[a], boxes[same]) <= thr)
    for i in set(range(len(rows))) - set(kept.tolist()):  # every dropped box lost to a kept, better one
        rivals = kept[(classes[kept] == classes[i]) & (scores[kept] >= scores[i])]
        assert np.any(box_iou(boxes[i], boxes[rivals]) > thr)


def test_box_iou_values() -> None:
    np.testing.assert_allclose(box_iou([0, 0, 2, 2], [[1, 1, 3, 3], [0, 0, 2, 2], [5, 5, 6, 6], [1, 1, 1, 1]]),
                               [1 / 7, 1.0, 0.0, 0.0])
