"""YOLO11 (or YOLOv8) object detection from an ONNX export, run with onnxruntime.

Export a model where the weights are available (none can be downloaded on the project machines)::

    pip install ultralytics
    yolo export model=yolo11n.pt format=onnx        # -> yolo11n.onnx, input 1x3x640x640

The export's output is ``(1, 4 + num_classes, N)``: per candidate box ``cx, cy, w, h`` in network-input
pixels, then one already-sigmoid-ed score per class (no objectness in v8/v11). The transposed layout
``(1, N, 4 + num_classes)`` is accepted as well. Exports with built-in NMS (``nms=True``) are not.
"""

from __future__ import annotations

import ast
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.autonomy.detection import Detection, Detector
from camteleop.config import DetectionConfig
from camteleop.errors import CamTeleopError, ConfigError, DependencyError, InvalidInputError
from camteleop.types import check_rgb_image

log = logging.getLogger(__name__)

#: The 80 COCO class names in the order of the YOLO COCO models' class ids.
COCO_CLASS_NAMES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow",
    "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard",
    "tennis racket", "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard", "cell phone",
    "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors", "teddy bear",
    "hair drier", "toothbrush",
)

PAD_VALUE = 114  # grey border of the letterbox, as the YOLO models were trained with


@dataclass(frozen=True)
class Letterbox:
    """How an image is fitted into the square network input: scaled (aspect kept), then centred on a pad.

    ``p_input = p_original * scale + pad`` per axis, in the box convention (image spanning [0, W]).

    Attributes:
        width: Original image width, pixels.
        height: Original image height, pixels.
        input_size: Side of the square network input, pixels.
        scale_x: Resized width / original width.
        scale_y: Resized height / original height (equal to ``scale_x`` up to rounding of the resized size).
        pad_x_px: Left padding, pixels.
        pad_y_px: Top padding, pixels.
    """

    width: int
    height: int
    input_size: int
    scale_x: float
    scale_y: float
    pad_x_px: int
    pad_y_px: int

    @staticmethod
    def fit(width: int, height: int, input_size: int) -> Letterbox:
        """The letterbox of a ``width`` x ``height`` image into an ``input_size`` square."""
        if min(width, height, input_size) <= 0:
            raise InvalidInputError(f"letterbox sizes must be positive, got {width}x{height} -> {input_size}")
        r = min(input_size / width, input_size / height)
        new_w = min(max(round(width * r), 1), input_size)
        new_h = min(max(round(height * r), 1), input_size)
        return Letterbox(width, height, input_size, new_w / width, new_h / height,
                         (input_size - new_w) // 2, (input_size - new_h) // 2)

    @property
    def resized_size(self) -> tuple[int, int]:
        """(width, height) of the scaled image inside the input."""
        return round(self.width * self.scale_x), round(self.height * self.scale_y)

    def apply(self, color_rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Resize and pad an image (of this letterbox's size) into the square input."""
        new_w, new_h = self.resized_size
        resized = cv2.resize(color_rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        out = np.full((self.input_size, self.input_size, 3), PAD_VALUE, dtype=np.uint8)
        out[self.pad_y_px:self.pad_y_px + new_h, self.pad_x_px:self.pad_x_px + new_w] = resized
        return out

    def to_input(self, boxes_xyxy: ArrayLike) -> NDArray[np.float64]:
        """Map (N, 4) boxes from original-image pixels to network-input pixels."""
        b = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        scale = np.array([self.scale_x, self.scale_y, self.scale_x, self.scale_y])
        pad = np.array([self.pad_x_px, self.pad_y_px, self.pad_x_px, self.pad_y_px], dtype=np.float64)
        return b * scale + pad

    def to_original(self, boxes_xyxy: ArrayLike) -> NDArray[np.float64]:
        """Map (N, 4) boxes from network-input pixels back to original-image pixels (not clipped)."""
        b = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        scale = np.array([self.scale_x, self.scale_y, self.scale_x, self.scale_y])
        pad = np.array([self.pad_x_px, self.pad_y_px, self.pad_x_px, self.pad_y_px], dtype=np.float64)
        return (b - pad) / scale


def preprocess(color_rgb: NDArray[np.uint8], input_size: int) -> tuple[NDArray[np.float32], Letterbox]:
    """Letterbox an RGB image into the network input: (1, 3, S, S) float32 in [0, 1], RGB channel order.

    Raises:
        InvalidInputError: The image is not H x W x 3 uint8.
    """
    color = check_rgb_image(color_rgb)
    h, w = color.shape[:2]
    box = Letterbox.fit(w, h, input_size)
    blob = box.apply(color).transpose(2, 0, 1)[np.newaxis].astype(np.float32) / np.float32(255.0)
    return np.ascontiguousarray(blob), box


def box_iou(box_xyxy: ArrayLike, boxes_xyxy: ArrayLike) -> NDArray[np.float64]:
    """IoU of one box (4,) with each of (N, 4) boxes; 0 where the union is empty."""
    a = np.asarray(box_xyxy, dtype=np.float64)
    b = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    iw = np.clip(np.minimum(a[2], b[:, 2]) - np.maximum(a[0], b[:, 0]), 0.0, None)
    ih = np.clip(np.minimum(a[3], b[:, 3]) - np.maximum(a[1], b[:, 1]), 0.0, None)
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def nms(boxes_xyxy: ArrayLike, scores: ArrayLike, iou_threshold: float,
        class_ids: ArrayLike | None = None) -> NDArray[np.intp]:
    """Greedy non-maximum suppression, separately per class.

    A box is dropped when it overlaps an already kept, higher-scoring box of the same class with
    IoU > ``iou_threshold``; so no two kept boxes of one class overlap more than that.

    Args:
        boxes_xyxy: (N, 4) boxes.
        scores: (N,) scores.
        iou_threshold: Overlap above which the lower-scoring box is dropped, in [0, 1].
        class_ids: (N,) classes; None: all boxes are one class.

    Returns:
        Indices of the kept boxes, highest score first.
    """
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    classes = np.zeros(len(s), np.int64) if class_ids is None else np.asarray(class_ids, np.int64).reshape(-1)
    if not (len(boxes) == len(s) == len(classes)):
        raise InvalidInputError(f"nms: {len(boxes)} boxes, {len(s)} scores and {len(classes)} class ids differ")
    keep: list[int] = []
    for c in np.unique(classes):
        order = np.flatnonzero(classes == c)
        order = order[np.argsort(-s[order], kind="stable")]
        while order.size:
            i = int(order[0])
            keep.append(i)
            rest = order[1:]
            order = rest[box_iou(boxes[i], boxes[rest]) <= iou_threshold]
    kept = np.asarray(keep, dtype=np.intp)
    return kept[np.argsort(-s[kept], kind="stable")]


def decode_output(output: ArrayLike, letterbox: Letterbox, num_classes: int, conf_threshold: float = 0.25,
                  iou_threshold: float = 0.45, max_detections: int = 300
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Turn the raw YOLO output into boxes in original-image pixels, scores and class ids.

    Args:
        output: (1, 4 + num_classes, N) or (1, N, 4 + num_classes) model output.
        letterbox: The letterbox used to make the input.
        num_classes: Number of classes the model predicts.
        conf_threshold: Keep candidates whose best class score is at least this.
        iou_threshold: Per-class NMS overlap threshold.
        max_detections: Keep at most this many (highest scores).

    Returns:
        (K, 4) boxes xyxy clipped to the image, (K,) scores, (K,) class ids; highest score first.

    Raises:
        InvalidInputError: The output shape does not fit a YOLO detection head with ``num_classes`` classes.
    """
    out = np.asarray(output)
    rows = 4 + num_classes
    if out.ndim == 3 and out.shape[0] == 1 and out.shape[1] == rows:
        pred = out[0].T
    elif out.ndim == 3 and out.shape[0] == 1 and out.shape[2] == rows:
        pred = out[0]
    else:
        raise InvalidInputError(
            f"YOLO output has shape {out.shape}; expected (1, {rows}, N) or (1, N, {rows}) for a detection "
            f"model with {num_classes} classes. Use a plain detection export (not segment/pose, not nms=True) "
            f"and class names matching the model")
    pred = pred.astype(np.float64, copy=False)
    pred = pred[np.all(np.isfinite(pred), axis=1)]
    class_scores = pred[:, 4:]
    class_ids = np.argmax(class_scores, axis=1) if len(pred) else np.zeros(0, np.int64)
    scores = class_scores[np.arange(len(pred)), class_ids]
    keep = scores >= conf_threshold
    pred, scores, class_ids = pred[keep], scores[keep], class_ids[keep]
    cx, cy, w, h = pred[:, 0], pred[:, 1], pred[:, 2], pred[:, 3]
    boxes_in = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    boxes = letterbox.to_original(boxes_in)
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0.0, letterbox.width)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0.0, letterbox.height)
    inside = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])  # boxes entirely in the padding vanish
    boxes, scores, class_ids = boxes[inside], scores[inside], class_ids[inside]
    kept = nms(boxes, scores, iou_threshold, class_ids)[:max_detections]
    return boxes[kept], np.clip(scores[kept], 0.0, 1.0), class_ids[kept].astype(np.int64)


def _metadata_names(meta: dict[str, str]) -> tuple[str, ...] | None:
    """Class names from an ultralytics export's metadata ("names": "{0: 'person', ...}"), if present."""
    raw = meta.get("names")
    if raw is None:
        return None
    try:
        names = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        log.warning("ignoring unreadable class names in the model metadata: %.80s", raw)
        return None
    if isinstance(names, dict) and sorted(names) == list(range(len(names))):
        return tuple(str(names[i]) for i in range(len(names)))
    if isinstance(names, list):
        return tuple(str(n) for n in names)
    return None


class YoloOnnxDetector(Detector):
    """A YOLO11/YOLOv8 detection model exported to ONNX, run with onnxruntime on CPU (or another provider).

    Args:
        model_path: The ``.onnx`` file.
        class_names: Class names in class-id order; None: the names stored in the export's metadata, else COCO.
        input_size: Side of the square network input, pixels (the export's ``imgsz``).
        conf_threshold: Keep detections with at least this confidence, [0, 1].
        iou_threshold: Per-class NMS overlap threshold, [0, 1].
        providers: onnxruntime execution providers, in order of preference.
        max_detections: Most detections returned per image.
        num_threads: onnxruntime intra-op threads (None: its default).

    Raises:
        DependencyError: onnxruntime is not installed.
        InvalidInputError: The model file is missing or not a loadable ONNX model, or its input size differs.
        ConfigError: Bad thresholds or an unavailable provider.
    """

    def __init__(self, model_path: str | Path, class_names: Sequence[str] | None = None, input_size: int = 640,
                 conf_threshold: float = 0.25, iou_threshold: float = 0.45,
                 providers: Sequence[str] = ("CPUExecutionProvider",), max_detections: int = 300,
                 num_threads: int | None = None) -> None:
        for name, value in (("conf_threshold", conf_threshold), ("iou_threshold", iou_threshold)):
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ConfigError(f"{name} must be in [0, 1], got {value!r}")
        if input_size < 32 or input_size % 32:
            raise ConfigError(f"input_size must be a positive multiple of 32 (YOLO stride), got {input_size}")
        if max_detections < 1:
            raise ConfigError(f"max_detections must be >= 1, got {max_detections}")
        path = Path(model_path)
        if not path.is_file():
            raise InvalidInputError(
                f"YOLO ONNX model not found: {path}. Export one with ultralytics where the weights are available "
                f"(pip install ultralytics; yolo export model=yolo11n.pt format=onnx) and pass the .onnx path")
        try:
            import onnxruntime as ort
        except ImportError as exc:
            raise DependencyError(f"onnxruntime is not available: {exc}. Install it with: "
                                  f"pip install 'camteleop[yolo]'") from exc
        available = ort.get_available_providers()
        missing = [p for p in providers if p not in available]
        if missing or not providers:
            raise ConfigError(f"onnxruntime providers {list(missing or providers)} are not available; "
                              f"available: {available}")
        options = ort.SessionOptions()
        if num_threads is not None:
            options.intra_op_num_threads = int(num_threads)
        try:
            self._session: Any = ort.InferenceSession(str(path), sess_options=options, providers=list(providers))
        except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
            raise InvalidInputError(f"cannot load ONNX model {path}: {exc}") from exc
        inp = self._session.get_inputs()[0]
        self._input_name: str = inp.name
        self._input_dtype = np.float16 if inp.type == "tensor(float16)" else np.float32
        fixed = [d for d in inp.shape[2:] if isinstance(d, int)]
        if len(inp.shape) != 4 or any(d != input_size for d in fixed):
            raise InvalidInputError(f"model {path} takes input {inp.shape}; expected (1, 3, {input_size}, "
                                    f"{input_size}): pass input_size matching the export's imgsz")
        if class_names is None:
            meta = self._session.get_modelmeta().custom_metadata_map
            class_names = _metadata_names(meta) or COCO_CLASS_NAMES
        if not class_names:
            raise ConfigError("class_names must not be empty")
        self.class_names: tuple[str, ...] = tuple(class_names)
        self.model_path = path
        self.input_size = input_size
        self.conf_threshold = float(conf_threshold)
        self.iou_threshold = float(iou_threshold)
        self.max_detections = max_detections
        log.info("YOLO ONNX model %s loaded (%d classes, input %d, providers %s)", path, len(self.class_names),
                 input_size, self._session.get_providers())

    @staticmethod
    def from_config(cfg: DetectionConfig, class_names: Sequence[str] | None = None) -> YoloOnnxDetector:
        """Build one from the ``detection`` config section (``model_path`` must be set)."""
        if cfg.model_path is None:
            raise ConfigError("detection.model_path is not set: export a model with ultralytics "
                              "(yolo export model=yolo11n.pt format=onnx) and set detection.model_path")
        return YoloOnnxDetector(cfg.model_path, class_names, cfg.input_size, cfg.conf_threshold, cfg.iou_threshold)

    def detect(self, color_rgb: NDArray[np.uint8]) -> list[Detection]:
        """Detect objects in one RGB image (boxes in its pixels, no masks), highest confidence first.

        Raises:
            InvalidInputError: Bad image, or a model output that does not fit ``class_names``.
            CamTeleopError: The detector was closed.
        """
        if self._session is None:
            raise CamTeleopError("YoloOnnxDetector is closed; create a new one")
        blob, box = preprocess(color_rgb, self.input_size)
        output = self._session.run(None, {self._input_name: blob.astype(self._input_dtype, copy=False)})[0]
        boxes, scores, class_ids = decode_output(output, box, len(self.class_names), self.conf_threshold,
                                                 self.iou_threshold, self.max_detections)
        return [Detection(self.class_names[int(c)], int(c), (float(b[0]), float(b[1]), float(b[2]), float(b[3])),
                          float(s)) for b, s, c in zip(boxes, scores, class_ids, strict=True)]

    def close(self) -> None:
        """Release the onnxruntime session."""
        self._session = None


__all__ = ["COCO_CLASS_NAMES", "Letterbox", "YoloOnnxDetector", "box_iou", "decode_output", "nms", "preprocess"]
