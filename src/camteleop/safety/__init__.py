"""The safety layer between the controller and any robot (DESIGN.md section 2, issue 3).

* :mod:`~camteleop.safety.collision`: the robot + scene collision model and the command checker;
* :mod:`~camteleop.safety.ik`: collision-aware differential IK (mink);
* :mod:`~camteleop.safety.workspace`: reach sphere, floor/table heights, body keep-out;
* :mod:`~camteleop.safety.planner`: OMPL joint-space moves, timed within the limits;
* :mod:`~camteleop.safety.filter`: :class:`SafetyLayer`, the only caller of ``RobotBackend.command``.

MuJoCo, mink and OMPL are imported when these classes are built, not when this package is imported.
"""

from camteleop.safety.collision import CollisionChecker, CollisionModel, CollisionReport
from camteleop.safety.filter import SafetyCounters, SafetyDecision, SafetyLayer
from camteleop.safety.ik import CollisionAwareIK, IKSolution, IKStep
from camteleop.safety.planner import JointPlanner, JointTrajectory, PlanResult
from camteleop.safety.workspace import Workspace, WorkspaceResult

__all__ = [
    "CollisionAwareIK",
    "CollisionChecker",
    "CollisionModel",
    "CollisionReport",
    "IKSolution",
    "IKStep",
    "JointPlanner",
    "JointTrajectory",
    "PlanResult",
    "SafetyCounters",
    "SafetyDecision",
    "SafetyLayer",
    "Workspace",
    "WorkspaceResult",
]
