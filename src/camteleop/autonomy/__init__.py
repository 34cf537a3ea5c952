"""Semi-autonomous grasping: detect objects, choose the target, (later) run the grasp routine.

``detection`` holds the :class:`Detection` type, the :class:`Detector` interface and the simulator's
segmentation detector; ``yolo_onnx`` a YOLO11 ONNX detector (onnxruntime, imported lazily); ``selection`` the
choice of the grasp target by confidence and distance.
"""
