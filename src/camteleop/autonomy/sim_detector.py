"""``SimDetector``: the simulation's stand-in for YOLO, from the simulated hand camera's segmentation."""

from __future__ import annotations

from camteleop.autonomy.detection import Detection, SegmentationDetector
from camteleop.config import DetectionConfig
from camteleop.robots.sim import SimRobot
from camteleop.types import RGBDFrame


class SimDetector:
    """Renders the hand camera (colour, depth, segmentation) and detects the scene's graspable objects.

    Detections carry the object's class label (``chips_can``, ``bottle``, ...), a box, a mask and a noisy
    confidence; misses and false positives follow the ``detection`` config section.

    Args:
        robot: The simulated robot (connected).
        cfg: Detection settings (noise, misses, false positives, seed).
    """

    def __init__(self, robot: SimRobot, cfg: DetectionConfig) -> None:
        self.robot = robot
        geoms = robot.object_geoms()
        labels = {o.name: o.label for o in robot.scene.objects}
        names = sorted(set(geoms.values()))
        index = {name: i for i, name in enumerate(names)}
        self._detector = SegmentationDetector.from_config(
            {g: labels[n] for g, n in geoms.items()}, cfg, instances={g: index[n] for g, n in geoms.items()})

    def detect(self, camera: str = "hand") -> tuple[RGBDFrame, list[Detection]]:
        """Render the camera and detect: (the RGB-D frame, detections highest confidence first)."""
        frame = self.robot.rgbd_frame(camera)
        labels = self.robot.render_segmentation(camera)
        return frame, self._detector.detect_labels(frame.color, labels)
