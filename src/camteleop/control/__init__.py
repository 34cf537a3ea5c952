"""Shared control: the operator-to-robot mapping, the mode state machine and the manual assist.

Pure logic between perception and the safety layer: ``OperatorObservation`` in, ``ArmCommand`` out.
"""

from camteleop.control.assist import PotentialFieldAssist, attraction_body
from camteleop.control.mapping import (
    AbsoluteMapping,
    ClutchMapping,
    MappingNotEngagedError,
    OperatorMapping,
    axis_matrix,
    mapping_from_config,
    roll_from_quat_xyzw,
)
from camteleop.control.shared import ControlContext, ControlEvent, GraspRequest, GraspStatus, SharedController

__all__ = [
    "AbsoluteMapping",
    "ClutchMapping",
    "ControlContext",
    "ControlEvent",
    "GraspRequest",
    "GraspStatus",
    "MappingNotEngagedError",
    "OperatorMapping",
    "PotentialFieldAssist",
    "SharedController",
    "attraction_body",
    "axis_matrix",
    "mapping_from_config",
    "roll_from_quat_xyzw",
]
