"""The loop's allowed-contacts policy: which objects the gripper may touch, as the hand and the objects move."""

from __future__ import annotations

import numpy as np

from camteleop.config import Config
from camteleop.geometry import Pose
from camteleop.teleop.loop import RELEASE_CLEAR_M, Autonomy


class _SafetyRecorder:
    """Records what the policy tells the safety layer (the two calls it makes)."""

    def __init__(self) -> None:
        self.allowed: list[str] = []
        self.poses: dict[str, Pose] = {}

    def set_object_pose(self, name: str, body_T_object: Pose) -> None:
        self.poses[name] = body_T_object

    def set_allowed_contacts(self, names: list[str]) -> None:
        self.allowed = list(names)


def _sync(policy: Autonomy, safety: _SafetyRecorder, bottle_m, hand_m, held: str | None = None,
          bottle_rotation: np.ndarray | None = None) -> list[str]:
    rotation = np.eye(3) if bottle_rotation is None else bottle_rotation
    poses = {"bottle": Pose(rotation, np.asarray(bottle_m, float)),
             "can": Pose(translation=np.array([0.7, 0.2, -0.12]))}
    policy._sync_objects(safety, poses, held, None, Pose(translation=np.asarray(hand_m, float)))  # type: ignore[arg-type]
    return safety.allowed


def test_a_released_object_stays_allowed_until_the_hand_leaves_it_and_while_it_hangs_on_the_jaws() -> None:
    policy, safety = Autonomy(Config()), _SafetyRecorder()
    radius = Config().grasp.over_object_radius_m
    bottle = np.array([0.33, -0.53, -0.5])
    hand = bottle + np.array([radius + 0.05, 0.0, 0.2])  # a tipped bottle: its base is not under the hand
    up = np.array([0.0, 0.0, 1.0])
    assert _sync(policy, safety, bottle, hand, held="bottle") == ["bottle"]
    # Released: the hand backs off upwards; allowed until it is RELEASE_CLEAR_M further from the bottle.
    assert _sync(policy, safety, bottle, hand + 0.9 * RELEASE_CLEAR_M * up) == ["bottle"]
    assert _sync(policy, safety, bottle, hand + 1.1 * RELEASE_CLEAR_M * up) == []
    # Another release where the bottle hangs on the open jaws: it rises with the hand and stays allowed.
    assert _sync(policy, safety, bottle, hand, held="bottle") == ["bottle"]
    for dz in np.linspace(0.0, 0.5, 11):
        assert _sync(policy, safety, bottle + dz * up, hand + dz * up) == ["bottle"]
    # The other object never became allowed (the hand was never over it).
    assert "can" not in safety.allowed


def test_a_bottle_that_swings_while_it_hangs_on_the_jaws_stays_allowed() -> None:
    """Hanging by its neck from the open jaw, the bottle tips 80 degrees about the neck: its base swings 25 cm."""
    from camteleop.geometry import rotation_from_rotvec

    policy, safety = Autonomy(Config()), _SafetyRecorder()
    base = np.array([0.33, -0.53, -0.5])
    neck = np.array([0.0, 0.0, 0.2])  # in the bottle's frame, where the jaw holds it
    hand = base + neck
    assert _sync(policy, safety, base, hand, held="bottle") == ["bottle"]
    for tilt_deg in np.linspace(0.0, 80.0, 9):
        r = rotation_from_rotvec(np.array([np.radians(tilt_deg), 0.0, 0.0]))
        swung_base = hand - r @ neck  # the neck stays at the jaw
        assert _sync(policy, safety, swung_base, hand, bottle_rotation=r) == ["bottle"], tilt_deg
    # The hand leaves the neck (in the bottle's frame): no longer allowed.
    assert _sync(policy, safety, swung_base, hand + np.array([0.0, 0.0, 1.1 * RELEASE_CLEAR_M]),
                 bottle_rotation=r) == []
