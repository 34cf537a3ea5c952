"""The paper's task for the virtual operator: pick two objects from the table and place them in the storage box.

The operator's goals are computed from the scene as a person would judge them by eye (the true object
positions), while the robot side only ever sees the operator through the camera. In manual mode the operator
positions the gripper and closes and opens it; in semi-autonomous mode the operator brings the hand over the
object and closes the fist, and the robot's grasp routine does the rest.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from camteleop.autonomy.grasp import OBJECT_MODELS, plan_topdown_grasp, shoulder_yaw_rad
from camteleop.config import GraspConfig
from camteleop.robots.scenes import SceneSpec
from camteleop.robots.spot_model import BODY_HEIGHT_M
from camteleop.types import ControlMode, Gesture
from camteleop.virtual.operator import CheckHeld, FollowRobot, MoveTo, Phase, Show

#: Where the operator holds the gripper between tasks (body frame, metres).
HOME_BODY_M = np.array([0.62, 0.0, 0.30])
CARRY_HEIGHT_M = 0.36  # hand height while carrying: a 23 cm can clears the bottle and the box walls
#: Where the operator aims the held object's bottom when lowering it into the box, above the floor: a little
#: below it, so that the object stands on the floor when the hand opens (the operator stops when the hand stops;
#: where the jaws hold it varies by centimetres). Released higher (8 cm, and still at 1-3 cm on some seeds), the
#: opening jaw kicked a tall bottle's neck sideways, and it tipped over and hung on the jaw by its neck.
RELEASE_GAP_M = -0.005
#: Where in the box the hand lets go of each object, (x, y) from the box's centre in metres: apart (an object
#: released on top of another tips over and is thrown out), and where the opening jaw has room inside the
#: walls: it swings away from the shoulder, towards the box's far (right) wall, and its pads pass within 1 cm
#: of the front wall from 8 cm off centre (the swing clears the walls by at least 3 cm at these places).
BOX_SLOTS_M = ((0.05, 0.05), (-0.07, 0.06))
#: Room a person leaves between the fixed jaw and the object when aiming by hand (the routine leaves
#: ``grasp.jaw_clearance_m``): the mapped wrist wavers by a centimetre or two, and a jaw set down on a thin
#: neck stops on it; with 2 cm beside the can the closing jaw pushed the can that far, the arm yielded up and
#: away by 3-4 cm instead of the can sliding, and the jaws held only its rim (it slipped out on the lift).
#: A thin neck gets more room. With 3.5 cm the opened jaw first met the neck's top edge (it does at any room)
#: and wedged on it for most of its stroke: the hand was levered 4 cm up, and the jaws held the rim only.
MANUAL_JAW_CLEARANCE_M = 0.012
THIN_M, THIN_JAW_CLEARANCE_M = 0.05, 0.02  # objects narrower than THIN_M get THIN_JAW_CLEARANCE_M
#: A person waits for the robot's hand to come this close to where the wrist sent it before the next step of a
#: carry (the lift before going sideways, above the box before lowering), metres.
REACH_M = 0.04
#: Where a person pauses the open jaws on the way down to a grasp: their tips a few centimetres above the object.
JUST_ABOVE_M = np.array([0.0, 0.0, 0.08])

G = Gesture


def _object_top_body(scene: SceneSpec, name: str) -> np.ndarray:
    obj = scene.object(name)
    top = max(s.pos_m[2] + s.size[-1] for s in obj.shapes)
    return np.array([obj.pos_m[0], obj.pos_m[1], obj.pos_m[2] + top - BODY_HEIGHT_M])


def _box_floor_body(scene: SceneSpec) -> np.ndarray:
    """The centre of the storage box's floor surface, body frame."""
    box = next(o for o in scene.obstacles if o.kind == "storage_box")
    floor = next(s for s in box.shapes if s.part == "floor")
    floor_z = box.pos_m[2] + floor.pos_m[2] + floor.size[2] - BODY_HEIGHT_M
    return np.array([box.pos_m[0], box.pos_m[1], floor_z])


def _base_body(scene: SceneSpec, name: str) -> np.ndarray:
    """Where an object's base centre stands at the start, body frame."""
    return np.subtract(scene.object(name).pos_m, (0.0, 0.0, BODY_HEIGHT_M))


def _at(scene: SceneSpec, name: str, p_body: np.ndarray) -> tuple[str, np.ndarray]:
    """A ``MoveTo.on_object`` aim: ``p_body`` as an offset from the object's base, so it follows the object."""
    return name, np.asarray(p_body, float) - _base_body(scene, name)


def _carry_to_box(scene: SceneSpec, name: str, p_grasp: np.ndarray, yaw_from: float, gesture: Gesture,
                  slot: int, retry_back: int) -> list[Phase]:
    """Lift, check the object came along, go around the other objects to the box, lower it into it, let go.

    The object goes to the box's ``slot``-th place; ``p_grasp`` is where the hand holds it (body frame). When the
    object did not come up, the operator goes back ``retry_back`` phases before the lift and tries again.
    """
    floor = _box_floor_body(scene)
    box = floor + np.array([*BOX_SLOTS_M[slot % len(BOX_SLOTS_M)], 0.0])
    hand_above_bottom = p_grasp[2] - _base_body(scene, name)[2]
    up = np.array([p_grasp[0], p_grasp[1], CARRY_HEIGHT_M])
    via = np.array([0.5 * (p_grasp[0] + box[0]) - 0.05, 0.5 * (p_grasp[1] + box[1]), CARRY_HEIGHT_M])
    above_box = np.array([box[0], box[1], CARRY_HEIGHT_M])
    release = np.array([box[0], box[1], box[2] + hand_above_bottom + RELEASE_GAP_M])
    return [
        MoveTo(up, yaw_from, gesture, "lift", speed_mps=0.3, hold_s=0.2, correct=False, reach_m=REACH_M),
        CheckHeld(gesture, 0.3, f"did the {name} come up?", back=retry_back + 1),
        MoveTo(via, shoulder_yaw_rad(via), gesture, "carry around the table", speed_mps=0.5, hold_s=0.0, correct=False),
        MoveTo(above_box, shoulder_yaw_rad(box), gesture, "above the box", speed_mps=0.5, hold_s=0.5, correct=False,
               reach_m=REACH_M),
        Show(G.NONE, 0.5, "hand out of view while carrying (the gripper must stay closed)"),
        MoveTo(release, shoulder_yaw_rad(box), gesture, "lower into the box", speed_mps=0.25, hold_s=0.4),
        Show(G.OPEN_PALM, 1.0, "release"),
        MoveTo(above_box, shoulder_yaw_rad(box), G.OPEN_PALM, "out of the box", speed_mps=0.4, hold_s=0.2,
               correct=False),
    ]


def manual_task(scene: SceneSpec, objects: tuple[str, ...], grasp: GraspConfig) -> list[Phase]:
    """One finger for manual mode; for each object: aim above it, descend, fist, carry, open palm."""
    phases: list[Phase] = [Show(G.OPEN_PALM, 0.6, "hand in view"),
                           Show(G.ONE, 1.0, "one finger: manual mode", until_mode=ControlMode.MANUAL),
                           MoveTo(HOME_BODY_M, 0.0, G.OPEN_PALM, "home", speed_mps=0.4)]
    for slot, name in enumerate(objects):
        model = OBJECT_MODELS[scene.object(name).label]
        # Around a thin neck a person leaves more room than around a can.
        room = MANUAL_JAW_CLEARANCE_M if model.width_m > THIN_M else THIN_JAW_CLEARANCE_M
        aim = dataclasses.replace(grasp, jaw_clearance_m=max(grasp.jaw_clearance_m, room))
        plan = plan_topdown_grasp(name, _object_top_body(scene, name), model, aim)
        yaw = shoulder_yaw_rad(plan.body_T_grasp.translation)
        pregrasp, grasp_p = plan.body_T_pregrasp.translation, plan.body_T_grasp.translation
        phases += [
            MoveTo(pregrasp, yaw, G.OPEN_PALM, f"above the {name}", hold_s=0.8, on_object=_at(scene, name, pregrasp)),
            # Stop with the jaws just above the object and line them up, then the last few centimetres.
            MoveTo(grasp_p + JUST_ABOVE_M, yaw, G.OPEN_PALM, f"just above the {name}", speed_mps=0.15, hold_s=1.0,
                   on_object=_at(scene, name, grasp_p + JUST_ABOVE_M)),
            MoveTo(grasp_p, yaw, G.OPEN_PALM, f"down to the {name}", speed_mps=0.08, hold_s=1.2,
                   on_object=_at(scene, name, grasp_p), landed_back=1),
            Show(G.FIST, 1.2, f"fist: close on the {name}"),
            *_carry_to_box(scene, name, grasp_p, yaw, G.FIST, slot, retry_back=4),
        ]
    phases.append(MoveTo(HOME_BODY_M, 0.0, G.OPEN_PALM, "home", speed_mps=0.4))
    return phases


def semi_task(scene: SceneSpec, objects: tuple[str, ...], grasp: GraspConfig) -> list[Phase]:
    """Two fingers for semi-autonomous mode; for each object: hand over it, fist, wait, carry, open palm."""
    phases: list[Phase] = [Show(G.OPEN_PALM, 0.6, "hand in view"),
                           Show(G.TWO, 1.0, "two fingers: semi mode", until_mode=ControlMode.SEMI),
                           MoveTo(HOME_BODY_M, 0.0, G.OPEN_PALM, "home", speed_mps=0.4)]
    for slot, name in enumerate(objects):
        top = _object_top_body(scene, name)
        # Where the routine will hold it (the operator has watched it grasp).
        p_grasp = plan_topdown_grasp(name, top, OBJECT_MODELS[scene.object(name).label], grasp).body_T_grasp.translation
        above = top + np.array([0.0, 0.0, grasp.approach_height_m + 0.12])
        phases += [
            MoveTo(above, shoulder_yaw_rad(top), G.OPEN_PALM, f"over the {name}", hold_s=0.8,
                   on_object=_at(scene, name, above)),
            Show(G.FIST, 0.6, f"fist over the {name}: grasp it"),
            FollowRobot(G.FIST, "the robot grasps; the hand follows"),
            *_carry_to_box(scene, name, p_grasp, shoulder_yaw_rad(top), G.FIST, slot, retry_back=3),
        ]
    phases.append(MoveTo(HOME_BODY_M, 0.0, G.OPEN_PALM, "home", speed_mps=0.4))
    return phases
