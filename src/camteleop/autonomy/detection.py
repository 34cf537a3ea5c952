"""Object detections and the detector interface, plus a detector that reads a simulator's segmentation image.

Box convention (shared by every detector): ``box_xyxy_px`` holds continuous pixel coordinates in which the
image spans ``[0, W] x [0, H]`` and pixel ``(col, row)`` covers ``[col, col + 1) x [row, row + 1)`` (the
YOLO convention). A mask ``(H, W)`` is True on the object's pixels. Array indices (and
:class:`~camteleop.types.Intrinsics`) put pixel centres at integer coordinates, i.e. ``index = box - 0.5``.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camteleop.config import DetectionConfig
from camteleop.errors import InvalidInputError
from camteleop.types import check_rgb_image

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Detection:
    """One detected object in one image.

    Attributes:
        class_name: Class label (a COCO name such as "bottle", or a simulation label such as "chips_can").
        class_id: The detector's index of the class.
        box_xyxy_px: (x0, y0, x1, y1) in pixels, image spanning [0, W] x [0, H] (see the module docstring).
        confidence: Detector confidence in [0, 1].
        mask: H x W bool array (read-only), True on the object's pixels, or None for box-only detectors.
    """

    class_name: str
    class_id: int
    box_xyxy_px: tuple[float, float, float, float]
    confidence: float
    mask: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.class_name, str) or not self.class_name:
            raise InvalidInputError(f"Detection.class_name must be a non-empty string, got {self.class_name!r}")
        if isinstance(self.class_id, bool) or not isinstance(self.class_id, int | np.integer):
            raise InvalidInputError(f"Detection.class_id must be an integer, got {self.class_id!r}")
        try:
            box = tuple(float(v) for v in self.box_xyxy_px)
        except (TypeError, ValueError):
            raise InvalidInputError(f"Detection.box_xyxy_px must be 4 numbers, got {self.box_xyxy_px!r}") from None
        if len(box) != 4 or not all(math.isfinite(v) for v in box):
            raise InvalidInputError(f"Detection.box_xyxy_px must be 4 finite numbers, got {self.box_xyxy_px!r}")
        if box[2] < box[0] or box[3] < box[1]:
            raise InvalidInputError(f"Detection.box_xyxy_px must satisfy x0 <= x1 and y0 <= y1, got {box}")
        conf = float(self.confidence)
        if not (math.isfinite(conf) and 0.0 <= conf <= 1.0):
            raise InvalidInputError(f"Detection.confidence must be in [0, 1], got {self.confidence!r}")
        object.__setattr__(self, "class_id", int(self.class_id))
        object.__setattr__(self, "box_xyxy_px", box)
        object.__setattr__(self, "confidence", conf)
        if self.mask is not None:
            mask = np.asarray(self.mask)
            if mask.ndim != 2 or mask.dtype != np.bool_:
                raise InvalidInputError(f"Detection.mask must be an H x W bool array, got shape {mask.shape} "
                                        f"dtype {mask.dtype}")
            mask = mask.copy()
            mask.setflags(write=False)
            object.__setattr__(self, "mask", mask)

    @property
    def area_px(self) -> float:
        """Box area in square pixels."""
        x0, y0, x1, y1 = self.box_xyxy_px
        return (x1 - x0) * (y1 - y0)

    @property
    def center_px(self) -> tuple[float, float]:
        """Box centre (x, y) in the box convention (image spanning [0, W])."""
        x0, y0, x1, y1 = self.box_xyxy_px
        return 0.5 * (x0 + x1), 0.5 * (y0 + y1)


class Detector(ABC):
    """Finds objects in an RGB image. Usable as a context manager; ``close()`` releases model resources."""

    @abstractmethod
    def detect(self, color_rgb: NDArray[np.uint8]) -> list[Detection]:
        """Detect objects in one image.

        Args:
            color_rgb: H x W x 3 uint8 RGB image.

        Returns:
            The detections, highest confidence first.

        Raises:
            InvalidInputError: The image is not H x W x 3 uint8.
        """

    def close(self) -> None:  # noqa: B027 - optional hook: detectors without resources need not override it
        """Release resources; safe to call twice."""

    def __enter__(self) -> Detector:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _check_probability(value: float, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise InvalidInputError(f"{name} must be a probability in [0, 1], got {value!r}")
    return v


def _check_labels(labels: Any, shape: tuple[int, int]) -> NDArray[np.int64]:
    if not isinstance(labels, np.ndarray) or not np.issubdtype(labels.dtype, np.integer):
        raise InvalidInputError(f"labels must be an integer numpy array (H x W object ids, or MuJoCo's H x W x 2 "
                                f"(objid, objtype)), got {type(labels).__name__} "
                                f"{getattr(labels, 'dtype', '')}")
    if labels.ndim == 3 and labels.shape[2] == 2:
        labels = labels[..., 0]  # MuJoCo segmentation rendering: channel 0 is the object id
    if labels.shape != shape:
        raise InvalidInputError(f"labels must be {shape[0]} x {shape[1]} like the color image (or H x W x 2), "
                                f"got shape {labels.shape}")
    return labels.astype(np.int64, copy=False)


class SegmentationDetector(Detector):
    """A detector for simulation: boxes and masks from a per-pixel object-id image, with configurable errors.

    Each label id maps to a class; ids that share an instance key (e.g. the geoms of one object) merge into
    one detection. Negative ids and ids missing from ``class_names`` (table, robot, background) are ignored.
    Per frame and per visible object: the object is missed with ``miss_probability``; otherwise its
    confidence is ``confidence_base`` plus Gaussian noise (std ``confidence_noise``), clipped to [0.01, 1].
    With ``false_positive_probability`` per frame one extra detection of a random class appears: a random box
    with confidence uniform in ``false_positive_confidence`` and no mask (there is no object behind it).

    The label image is not part of the RGB-only :meth:`Detector.detect` signature: call :meth:`detect_labels`
    (``detect`` raises an error saying so).

    Args:
        class_names: Label id -> class name.
        instances: Label id -> instance key, for objects made of several ids; None: each id is one object.
        min_pixels: Fewest visible pixels for an object to be detected (occluded objects drop out).
        confidence_base: Mean confidence of a true detection, [0, 1].
        confidence_noise: Standard deviation of the confidence noise, >= 0.
        miss_probability: Probability that a visible object is not reported, per frame.
        false_positive_probability: Probability of one false detection, per frame.
        false_positive_confidence: (low, high) confidence range of false detections.
        false_positive_classes: Classes a false detection can take; None: the classes of ``class_names``.
        seed: Seed of the random generator (None: nondeterministic).

    Raises:
        InvalidInputError: Empty mapping, bad probabilities or ranges.
    """

    def __init__(self, class_names: Mapping[int, str], *, instances: Mapping[int, int] | None = None,
                 min_pixels: int = 50, confidence_base: float = 0.9, confidence_noise: float = 0.05,
                 miss_probability: float = 0.0, false_positive_probability: float = 0.0,
                 false_positive_confidence: tuple[float, float] = (0.05, 0.3),
                 false_positive_classes: Sequence[str] | None = None, seed: int | None = 0) -> None:
        if not class_names:
            raise InvalidInputError("SegmentationDetector needs a non-empty label id -> class name mapping")
        ids = [int(i) for i in class_names]
        if min(ids) < 0:
            raise InvalidInputError(f"label ids must be >= 0 (negative ids mean background), got {min(ids)}")
        if isinstance(min_pixels, bool) or not isinstance(min_pixels, int) or min_pixels < 1:
            raise InvalidInputError(f"min_pixels must be a positive integer, got {min_pixels!r}")
        if not (math.isfinite(confidence_noise) and confidence_noise >= 0.0):
            raise InvalidInputError(f"confidence_noise must be >= 0, got {confidence_noise!r}")
        lo, hi = (float(v) for v in false_positive_confidence)
        if not (0.0 <= lo <= hi <= 1.0):
            raise InvalidInputError(f"false_positive_confidence must be (low, high) with 0 <= low <= high <= 1, "
                                    f"got {false_positive_confidence!r}")
        self.class_names = {int(k): str(v) for k, v in class_names.items()}
        fp_classes = tuple(false_positive_classes) if false_positive_classes is not None \
            else tuple(sorted(set(self.class_names.values())))
        if not fp_classes:
            raise InvalidInputError("false_positive_classes must not be empty")
        self.false_positive_classes = fp_classes
        #: Every class this detector can report, sorted; a detection's class_id is its index here.
        self.classes: tuple[str, ...] = tuple(sorted(set(self.class_names.values()) | set(fp_classes)))
        self._class_id = {name: i for i, name in enumerate(self.classes)}
        self.min_pixels = min_pixels
        self.confidence_base = _check_probability(confidence_base, "confidence_base")
        self.confidence_noise = float(confidence_noise)
        self.miss_probability = _check_probability(miss_probability, "miss_probability")
        self.false_positive_probability = _check_probability(false_positive_probability,
                                                             "false_positive_probability")
        self.false_positive_confidence = (lo, hi)
        self._rng = np.random.default_rng(seed)
        # Lookup table: label id -> dense instance index (-1 = ignore), so one pass labels every pixel.
        keys: dict[int, object] = {i: (instances or {}).get(i, ("id", i)) for i in ids}
        unique_keys = list(dict.fromkeys(keys.values()))
        self._instance_class: list[str] = []
        for key in unique_keys:
            names = {self.class_names[i] for i in ids if keys[i] == key}
            if len(names) != 1:
                raise InvalidInputError(f"label ids of instance {key!r} map to different classes {sorted(names)}")
            self._instance_class.append(names.pop())
        self._lut = np.full(max(ids) + 1, -1, dtype=np.int64)
        for i in ids:
            self._lut[i] = unique_keys.index(keys[i])

    @staticmethod
    def from_config(class_names: Mapping[int, str], cfg: DetectionConfig,
                    instances: Mapping[int, int] | None = None) -> SegmentationDetector:
        """Build one with the simulation parameters of the ``detection`` config section."""
        return SegmentationDetector(class_names, instances=instances, min_pixels=cfg.min_pixels,
                                    confidence_base=cfg.confidence_base, confidence_noise=cfg.confidence_noise,
                                    miss_probability=cfg.miss_probability,
                                    false_positive_probability=cfg.false_positive_probability, seed=cfg.seed)

    def detect(self, color_rgb: NDArray[np.uint8]) -> list[Detection]:
        """Not available: this detector needs the segmentation image.

        Raises:
            InvalidInputError: Always; use :meth:`detect_labels` with the simulator's label image.
        """
        raise InvalidInputError("SegmentationDetector needs the per-pixel object-id image: call "
                                "detect_labels(color_rgb, labels) with the simulator's segmentation rendering")

    def detect_labels(self, color_rgb: NDArray[np.uint8], labels: NDArray[np.integer]) -> list[Detection]:
        """Detect objects from a label image.

        Args:
            color_rgb: The H x W x 3 uint8 RGB image (checked for shape; its content is not used).
            labels: H x W integer object ids (negative = background), or MuJoCo's H x W x 2 (objid, objtype)
                segmentation rendering, whose channel 0 is used.

        Returns:
            The detections, highest confidence first.

        Raises:
            InvalidInputError: Bad image or label image.
        """
        color = check_rgb_image(color_rgb)
        h, w = color.shape[:2]
        ids = _check_labels(labels, (h, w))
        inside = (ids >= 0) & (ids < self._lut.size)
        instance = np.full((h, w), -1, dtype=np.int64)
        instance[inside] = self._lut[ids[inside]]
        counts = np.bincount(instance[instance >= 0].ravel(), minlength=len(self._instance_class))
        detections: list[Detection] = []
        for k, n_px in enumerate(counts):
            if n_px == 0:
                continue
            name = self._instance_class[k]
            if n_px < self.min_pixels:
                log.debug("%s instance %d: %d visible pixels < min_pixels %d, not detected",
                          name, k, n_px, self.min_pixels)
                continue
            if self._rng.random() < self.miss_probability:
                log.debug("%s instance %d: missed (simulated)", name, k)
                continue
            mask = instance == k
            rows = np.flatnonzero(mask.any(axis=1))
            cols = np.flatnonzero(mask.any(axis=0))
            box = (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))
            conf = self.confidence_base + self.confidence_noise * self._rng.standard_normal()
            detections.append(Detection(name, self._class_id[name], box,
                                        float(np.clip(conf, 0.01, 1.0)), mask))
        if self._rng.random() < self.false_positive_probability:
            detections.append(self._false_positive(w, h))
        detections.sort(key=lambda d: -d.confidence)
        return detections

    def _false_positive(self, w: int, h: int) -> Detection:
        name = self.false_positive_classes[int(self._rng.integers(len(self.false_positive_classes)))]
        bw = w * self._rng.uniform(0.05, 0.3)
        bh = h * self._rng.uniform(0.05, 0.3)
        x0 = self._rng.uniform(0.0, w - bw)
        y0 = self._rng.uniform(0.0, h - bh)
        conf = self._rng.uniform(*self.false_positive_confidence)
        log.debug("false positive %s (simulated) at (%.0f, %.0f)", name, x0, y0)
        return Detection(name, self._class_id[name], (x0, y0, x0 + bw, y0 + bh), float(conf), None)


__all__ = ["Detection", "Detector", "SegmentationDetector"]
