"""The simulated Spot arm: a MuJoCo backend with cameras, object poses, contacts and injectable faults.

Physics runs headless and as fast as the CPU allows (:meth:`SimRobot.step`, :meth:`SimRobot.advance`); the
caller decides the pace. Images are rendered only when asked (:meth:`SimRobot.render`), with one cached
offscreen renderer (EGL, or OSMesa when EGL fails). :func:`solve_ik` is a small damped-least-squares IK
for test and scene setup only: it ignores collisions (the safety layer owns collision-aware IK).
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import math
import os
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.config import SimConfig
from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose, rotvec_from_rotation, trusted_pose
from camteleop.mjrender import OffscreenRenderer, import_mujoco
from camteleop.robots.base import (
    ARM_JOINT_NAMES,
    ARM_LOWER_RAD,
    ARM_UPPER_RAD,
    SPOT_JAW_JOINT,
    STOW_Q_RAD,
    RobotBackend,
    RobotDisconnectedError,
    RobotError,
    RobotState,
    SafeCommand,
    fraction_from_jaw_angle,
    jaw_angle_from_fraction,
)
from camteleop.robots.scenes import SceneSpec, build_model, get_scene
from camteleop.robots.spot_model import BODY_HEIGHT_M, WORLD_T_BODY, geom_group
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

#: Longest wait for the MuJoCo viewer to close its window, seconds.
VIEWER_CLOSE_S = 5.0

CAMERAS = ("scene", "hand")
FAULTS = ("unresponsive", "estop")
#: Unstowed arm, elbow up: hand level at about (0.75, 0, 0.30) m in the body frame.
READY_Q_RAD: tuple[float, ...] = (0.0, -1.83, 2.57, 0.0, -0.74, 0.0)
_INITIAL_POSES = {"stow": STOW_Q_RAD, "ready": READY_Q_RAD}
@dataclass(frozen=True)
class ContactInfo:
    """One active contact.

    Attributes:
        geom1: First geom's name.
        geom2: Second geom's name.
        group1: First geom's collision group ("arm", "gripper", "body", "legs", "environment", "objects").
        group2: Second geom's collision group.
        dist_m: Signed distance (negative: penetration), metres.
        normal_force_n: Normal force, newtons.
        p_body: Contact point in the body frame, metres.
    """

    geom1: str
    geom2: str
    group1: str | None
    group2: str | None
    dist_m: float
    normal_force_n: float
    p_body: tuple[float, float, float]


@dataclass(frozen=True)
class IKResult:
    """Result of :func:`solve_ik`.

    Attributes:
        q_arm_rad: Joint angles (within limits).
        converged: Whether both tolerances were met.
        position_error_m: Remaining hand position error, metres.
        rotation_error_rad: Remaining hand orientation error, radians.
        iterations: Iterations used.
    """

    q_arm_rad: NDArray[np.float64]
    converged: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int


def solve_ik(model: Any, body_T_hand_target: Pose, q_init: ArrayLike, *, data: Any = None,
             max_iterations: int = 300, damping: float = 0.02, tol_m: float = 1e-4, tol_rad: float = 1e-3,
             max_step_rad: float = 0.2) -> IKResult:
    """Damped-least-squares IK of the hand site, for tests and scene setup (ignores collisions).

    Args:
        model: A model from :func:`camteleop.robots.scenes.build_model`.
        body_T_hand_target: Wanted hand pose in the body frame.
        q_init: Seed joint angles (the solution stays near it).
        data: Scratch ``MjData`` to reuse (one is made if None); its state is overwritten.
        max_iterations: Iteration cap.
        damping: DLS damping (larger: slower but steadier near singularities).
        tol_m: Position tolerance, metres.
        tol_rad: Orientation tolerance, radians.
        max_step_rad: Largest joint change per iteration.
    """
    mujoco = import_mujoco()
    if data is None:
        data = mujoco.MjData(model)
    qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in ARM_JOINT_NAMES])
    dadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in ARM_JOINT_NAMES])
    site = model.site("hand").id
    world_T_target = WORLD_T_BODY @ body_T_hand_target
    q = np.clip(np.asarray(q_init, dtype=np.float64).reshape(6), ARM_LOWER_RAD, ARM_UPPER_RAD)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    err_p = err_r = np.inf
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        e_p = world_T_target.translation - data.site_xpos[site]
        e_r = rotvec_from_rotation(world_T_target.rotation @ data.site_xmat[site].reshape(3, 3).T)
        err_p, err_r = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
        if err_p < tol_m and err_r < tol_rad:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        jac = np.vstack([jacp[:, dadr], jacr[:, dadr]])
        e = np.concatenate([e_p, e_r])
        dq = np.asarray(jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), e), dtype=np.float64)
        step = float(np.max(np.abs(dq)))
        if step > max_step_rad:
            dq = dq * (max_step_rad / step)
        q = np.clip(q + dq, ARM_LOWER_RAD, ARM_UPPER_RAD)
    q.setflags(write=False)
    return IKResult(q, bool(err_p < tol_m and err_r < tol_rad), err_p, err_r, it)


class SimRobot(RobotBackend):
    """Spot arm in MuJoCo.

    ``command()`` sets the servo targets (joint targets the safety layer verified; clipped to the joint
    limits again here) and ``step()``/``advance()`` run the physics. Nothing runs in the background.

    Args:
        config: Simulation settings (scene, timestep, camera size, initial pose, viewer).
        scene: Overrides ``config.scene``: a registered scene name or a :class:`SceneSpec`.
    """

    def __init__(self, config: SimConfig | None = None, *, scene: str | SceneSpec | None = None) -> None:
        self._config = config if config is not None else SimConfig()
        chosen = scene if scene is not None else self._config.scene
        self._scene = get_scene(chosen) if isinstance(chosen, str) else chosen
        self._model: Any = None
        self._data: Any = None
        self._renderer: OffscreenRenderer | None = None
        self._viewer: Any = None
        self._viewer_threads: list[threading.Thread] = []
        self._held_at: tuple[float, str | None] = (math.nan, None)  # (sim time, held object) of the last state()
        self._fault: str | None = None
        self._seq = 0
        self._ik_data: Any = None

    # ---- lifecycle -------------------------------------------------------------------------------------

    def connect(self) -> None:
        """Build the model and reset to the configured initial pose. Idempotent."""
        if self._model is not None:
            return
        mujoco = import_mujoco()
        cfg = self._config
        model = build_model(self._scene, camera_width=cfg.camera_width, camera_height=cfg.camera_height,
                            timestep_s=cfg.timestep_s)
        self._model, self._data = model, mujoco.MjData(model)
        joint = [model.joint(n).id for n in ARM_JOINT_NAMES]
        self._arm_qadr = np.array([model.jnt_qposadr[j] for j in joint])
        self._arm_dadr = np.array([model.jnt_dofadr[j] for j in joint])
        self._arm_act = np.array([model.actuator(n).id for n in ARM_JOINT_NAMES])
        self._jaw_qadr = int(model.jnt_qposadr[model.joint(SPOT_JAW_JOINT.name).id])
        self._jaw_act = int(model.actuator(SPOT_JAW_JOINT.name).id)
        self._hand_site = int(model.site("hand").id)
        self._object_body = {o.name: int(model.body(o.body_name).id) for o in self._scene.objects}
        self._geom_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
                            for g in range(model.ngeom)]
        self._geom_groups = [geom_group(model, g) for g in range(model.ngeom)]
        # Per geom: index of the object it belongs to (-1: none) and jaw side (1 fixed, 2 moving, 0 neither).
        self._object_names = tuple(self._object_body)
        body_to_obj = {b: i for i, b in enumerate(self._object_body.values())}
        geom_body = [int(b) for b in model.geom_bodyid]
        self._geom_obj = np.array([body_to_obj.get(b, -1) for b in geom_body])
        finger = int(model.body("arm_link_fngr").id)
        self._geom_side = np.array([2 if b == finger else 1 if name.startswith("gripper_fixed") else 0
                                    for b, name in zip(geom_body, self._geom_names, strict=True)])
        self._estop_saved_flags = int(model.opt.disableflags)
        self.reset()
        log.info("SimRobot connected: scene %r, %d objects, timestep %.4f s", self._scene.name,
                 len(self._scene.objects), cfg.timestep_s)
        if cfg.viewer:
            self.launch_viewer()

    def disconnect(self) -> None:
        """Close the viewer and renderer and drop the simulation. Idempotent."""
        if self._viewer is not None:
            try:
                self._viewer.close()
            except Exception as exc:  # the viewer window may already be gone
                log.debug("viewer close failed: %s", exc)
            for thread in self._viewer_threads:
                thread.join(timeout=VIEWER_CLOSE_S)
                if thread.is_alive():
                    log.warning("the MuJoCo viewer did not close within %.0f s", VIEWER_CLOSE_S)
            self._viewer, self._viewer_threads = None, []
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._model = self._data = self._ik_data = None
        self._fault = None

    @property
    def is_connected(self) -> bool:
        """Whether the simulation exists (faults do not change this)."""
        return self._model is not None

    def __enter__(self) -> SimRobot:
        self.connect()
        return self

    # ---- RobotBackend ----------------------------------------------------------------------------------

    def _live(self) -> Any:
        if self._data is None:
            raise RobotDisconnectedError("SimRobot is not connected; call connect() (or use it as a context "
                                         "manager) first")
        if self._fault == "unresponsive":
            raise RobotDisconnectedError("the simulated robot is unresponsive (injected fault); "
                                         "call clear_fault() to restore it")
        return self._data

    def state(self) -> RobotState:
        """Read joints, gripper opening, the hand pose (body frame) and whether an object is held."""
        data = self._live()
        p_world = data.site_xpos[self._hand_site]
        # MuJoCo's frame matrix is a rotation by construction (Pose's own test is most of this call's cost).
        body_T_hand = trusted_pose(data.site_xmat[self._hand_site].reshape(3, 3), p_world - WORLD_T_BODY.translation)
        t_s = float(data.time)
        if self._held_at[0] != t_s:  # the contacts change only when the physics steps
            self._held_at = (t_s, self.held_object())
        return RobotState(data.qpos[self._arm_qadr].copy(), fraction_from_jaw_angle(data.qpos[self._jaw_qadr]),
                          body_T_hand, t_s, self._held_at[1] is not None, data.qvel[self._arm_dadr].copy())

    def command(self, cmd: SafeCommand) -> SafeCommand:
        """Set the joint and jaw servo targets; return the command as sent (joints clipped to the limits).

        Raises:
            RobotDisconnectedError: Not connected or unresponsive.
            RobotError: The simulated e-stop is engaged.
        """
        data = self._live()
        if self._fault == "estop":
            raise RobotError("the simulated e-stop is engaged; motors are off (call clear_fault() to release it)")
        q = np.clip(cmd.q_arm_rad, ARM_LOWER_RAD, ARM_UPPER_RAD)
        data.ctrl[self._arm_act] = q
        data.ctrl[self._jaw_act] = jaw_angle_from_fraction(cmd.gripper_open_fraction)
        if np.array_equal(q, cmd.q_arm_rad):
            return cmd
        hit = tuple(f"sim_joint_limit:{n}" for n, a, b in zip(ARM_JOINT_NAMES, q, cmd.q_arm_rad, strict=True)
                    if a != b)
        return dataclasses.replace(cmd, q_arm_rad=q, clamped=cmd.clamped + hit)

    def stop(self) -> None:
        """Hold the arm at its current joints (servo targets = positions); the jaw target is unchanged."""
        data = self._live()
        data.ctrl[self._arm_act] = data.qpos[self._arm_qadr]

    # ---- simulation --------------------------------------------------------------------------------------

    @property
    def model(self) -> Any:
        """The ``mujoco.MjModel`` (None when disconnected)."""
        return self._model

    @property
    def data(self) -> Any:
        """The ``mujoco.MjData`` (None when disconnected)."""
        return self._data

    @property
    def scene(self) -> SceneSpec:
        """The scene description."""
        return self._scene

    @property
    def time_s(self) -> float:
        """Simulated time, seconds."""
        return float(self._require().time)

    @property
    def timestep_s(self) -> float:
        """Physics step, seconds."""
        return float(self._require_model().opt.timestep)

    def _require(self) -> Any:
        if self._data is None:
            raise RobotDisconnectedError("SimRobot is not connected; call connect() first")
        return self._data

    def _require_model(self) -> Any:
        self._require()
        return self._model

    def step(self, n: int = 1) -> None:
        """Run ``n`` physics steps (faults do not stop the physics: an unresponsive robot keeps its targets)."""
        import mujoco

        data = self._require()
        if n < 1:
            raise InvalidInputError(f"step count must be >= 1, got {n}")
        mujoco.mj_step(self._model, data, nstep=int(n))
        if self._viewer is not None:
            self._sync_viewer()

    def advance(self, dt_s: float) -> float:
        """Run the physics for about ``dt_s`` seconds (a whole number of steps, at least one); return sim time."""
        if not np.isfinite(dt_s) or dt_s <= 0:
            raise InvalidInputError(f"dt_s must be a positive number of seconds, got {dt_s}")
        self.step(max(1, round(dt_s / self._model.opt.timestep)))
        return float(self._data.time)

    def reset(self, q_arm_rad: ArrayLike | None = None, gripper_open_fraction: float = 0.0) -> None:
        """Reset time, objects and arm (to ``q_arm_rad``, default the configured initial pose)."""
        import mujoco

        data = self._require()
        mujoco.mj_resetData(self._model, data)
        self._fault = None
        self._model.opt.disableflags = self._estop_saved_flags
        q = _INITIAL_POSES[self._config.initial_pose] if q_arm_rad is None else q_arm_rad
        self.set_arm_qpos(q, gripper_open_fraction)

    def set_arm_qpos(self, q_arm_rad: ArrayLike, gripper_open_fraction: float | None = None) -> None:
        """Teleport the arm (and jaw) to joint angles at rest, servo targets included (tests and resets)."""
        import mujoco

        data = self._require()
        q = np.asarray(q_arm_rad, dtype=np.float64).reshape(-1)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise InvalidInputError(f"q_arm_rad must be 6 finite joint angles, got {q_arm_rad!r}")
        if np.any(q < ARM_LOWER_RAD) or np.any(q > ARM_UPPER_RAD):
            raise InvalidInputError(f"q_arm_rad {q.tolist()} is outside the joint limits "
                                    f"{ARM_LOWER_RAD.tolist()} .. {ARM_UPPER_RAD.tolist()}")
        data.qpos[self._arm_qadr] = q
        data.qvel[self._arm_dadr] = 0.0
        data.ctrl[self._arm_act] = q
        if gripper_open_fraction is not None:
            if not 0.0 <= gripper_open_fraction <= 1.0:
                raise InvalidInputError(f"gripper_open_fraction must be in [0, 1], got {gripper_open_fraction}")
            jaw = jaw_angle_from_fraction(gripper_open_fraction)
            data.qpos[self._jaw_qadr] = jaw
            data.ctrl[self._jaw_act] = jaw
        mujoco.mj_forward(self._model, data)
        self._held_at = (math.nan, None)  # teleported: the contacts changed without a step

    def solve_ik(self, body_T_hand_target: Pose, q_init: ArrayLike | None = None, **kwargs: Any) -> IKResult:
        """:func:`solve_ik` on this model (seed: the current joints), leaving the simulation untouched."""
        import mujoco

        data = self._require()
        if self._ik_data is None:
            self._ik_data = mujoco.MjData(self._model)
        seed = data.qpos[self._arm_qadr] if q_init is None else q_init
        return solve_ik(self._model, body_T_hand_target, seed, data=self._ik_data, **kwargs)

    # ---- faults ------------------------------------------------------------------------------------------

    def simulate_fault(self, kind: str) -> None:
        """Inject a fault for safety tests.

        Args:
            kind: "unresponsive": state() and command() raise RobotDisconnectedError while the arm keeps its
                last targets; "estop": motors and gravity compensation off, command() raises RobotError.
        """
        import mujoco

        self._require()
        if kind not in FAULTS:
            raise InvalidInputError(f"unknown fault {kind!r}; choose one of {list(FAULTS)}")
        self._fault = kind
        if kind == "estop":
            self._model.opt.disableflags = self._estop_saved_flags | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        log.warning("SimRobot: injected fault %r", kind)

    def clear_fault(self) -> None:
        """Remove an injected fault (after an e-stop the servo targets are reset to the current joints)."""
        self._require()
        was_estop = self._fault == "estop"
        self._fault = None
        if was_estop:
            self._model.opt.disableflags = self._estop_saved_flags
            self.stop()

    @property
    def fault(self) -> str | None:
        """The injected fault, or None."""
        return self._fault

    # ---- scene queries -----------------------------------------------------------------------------------

    @property
    def object_names(self) -> tuple[str, ...]:
        """Names of the scene's graspable objects (bodies are ``obj_<name>``)."""
        self._require()
        return self._object_names

    def object_pose(self, name: str) -> Pose:
        """``body_T_object``: an object's pose in the body frame (origin at the centre of its base).

        Raises:
            InvalidInputError: Unknown object (the message lists the scene's objects).
        """
        data = self._require()
        key = name[4:] if name.startswith("obj_") else name
        if key not in self._object_body:
            raise InvalidInputError(f"no object {name!r} in scene {self._scene.name!r}; "
                                    f"objects: {list(self._object_body)}")
        b = self._object_body[key]
        return trusted_pose(data.xmat[b].reshape(3, 3), data.xpos[b] - (0.0, 0.0, BODY_HEIGHT_M))

    def held_object(self) -> str | None:
        """The object that touches both jaws (fixed pads and the moving finger), or None."""
        data = self._require()
        n = int(data.ncon)
        if n == 0:
            return None
        geoms = data.contact.geom[:n]
        obj, side = self._geom_obj[geoms], self._geom_side[geoms]
        touching: dict[int, int] = {}  # object -> bits of the jaw sides touching it (1: fixed pads, 2: finger)
        for i in np.flatnonzero(side.any(axis=1)).tolist():  # the few contacts of the jaws
            for k in range(2):
                if side[i, k] and obj[i, 1 - k] >= 0:
                    o = int(obj[i, 1 - k])
                    touching[o] = touching.get(o, 0) | int(side[i, k])
        for o, sides in touching.items():
            if sides == 3:
                return self._object_names[o]
        return None

    def contacts(self) -> list[ContactInfo]:
        """All active contacts with names, groups, distance and normal force."""
        import mujoco

        data = self._require()
        out = []
        force = np.zeros(6)
        for i in range(int(data.ncon)):
            c = data.contact[i]
            mujoco.mj_contactForce(self._model, data, i, force)
            g1, g2 = int(c.geom1), int(c.geom2)
            p = c.pos - (0.0, 0.0, BODY_HEIGHT_M)
            out.append(ContactInfo(self._geom_names[g1], self._geom_names[g2], self._geom_groups[g1],
                                   self._geom_groups[g2], float(c.dist), float(force[0]),
                                   (float(p[0]), float(p[1]), float(p[2]))))
        return out

    # ---- cameras -----------------------------------------------------------------------------------------

    def _camera_id(self, camera: str) -> int:
        if camera not in CAMERAS:
            raise InvalidInputError(f"unknown camera {camera!r}; choose one of {list(CAMERAS)}")
        return int(self._require_model().camera(camera).id)

    def camera_intrinsics(self, camera: str = "hand") -> Intrinsics:
        """Pinhole intrinsics of a camera at the configured image size (square pixels, centred)."""
        cam = self._camera_id(camera)
        w, h = self._config.camera_width, self._config.camera_height
        f = (h / 2.0) / np.tan(np.radians(float(self._model.cam_fovy[cam])) / 2.0)
        return Intrinsics(w, h, f, f, (w - 1) / 2.0, (h - 1) / 2.0)

    def body_T_camera(self, camera: str = "hand") -> Pose:
        """The camera's OpenCV optical frame (x right, y down, z forward) in the body frame."""
        cam = self._camera_id(camera)
        data = self._data
        r_mj = data.cam_xmat[cam].reshape(3, 3)
        return Pose(r_mj * np.array([1.0, -1.0, -1.0]), data.cam_xpos[cam] - (0.0, 0.0, BODY_HEIGHT_M))

    def render(self, camera: str = "scene",
               depth: bool = False) -> tuple[NDArray[np.uint8], NDArray[np.float32] | None]:
        """Render a camera: RGB (H x W x 3 uint8) and, if asked, depth (H x W float32 metres, NaN = nothing).

        Raises:
            DependencyError: No offscreen OpenGL (the message names the system packages).
        """
        self._camera_id(camera)
        if self._renderer is None:
            self._renderer = OffscreenRenderer(self._model, self._config.camera_height, self._config.camera_width)
        return self._renderer.render(self._data, camera, depth)

    def render_segmentation(self, camera: str = "hand") -> NDArray[np.int64]:
        """The geom id seen at each pixel of a camera (H x W, -1 = background)."""
        self._camera_id(camera)
        if self._renderer is None:
            self._renderer = OffscreenRenderer(self._model, self._config.camera_height, self._config.camera_width)
        return self._renderer.segmentation(self._data, camera)

    def object_geoms(self) -> dict[int, str]:
        """Geom id -> name of the graspable object it belongs to."""
        import mujoco

        m = self._model
        out: dict[int, str] = {}
        for name in self.object_names:
            body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj_{name}")
            out.update({g: name for g in range(m.ngeom) if int(m.geom_bodyid[g]) == body})
        return out

    def rgbd_frame(self, camera: str = "hand") -> RGBDFrame:
        """Render a camera as an :class:`RGBDFrame` (color, depth in metres, intrinsics, sim time)."""
        rgb, depth_m = self.render(camera, depth=True)
        self._seq += 1
        return RGBDFrame(rgb, depth_m, self.camera_intrinsics(camera), float(self._data.time), self._seq)

    # ---- viewer ------------------------------------------------------------------------------------------

    def launch_viewer(self) -> None:
        """Open MuJoCo's passive viewer (synced on every ``step``).

        Raises:
            RobotError: No display (DISPLAY/WAYLAND_DISPLAY unset).
        """
        self._require()
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise RobotError("no display for the MuJoCo viewer (DISPLAY/WAYLAND_DISPLAY unset); "
                             "set sim.viewer=false or run on a desktop")
        viewer = importlib.import_module("mujoco.viewer")
        before = set(threading.enumerate())
        self._viewer = viewer.launch_passive(self._model, self._data)
        # The viewer renders on a daemon thread of its own; disconnect waits for it to end, or it may still swap
        # buffers of a destroyed window as the process exits (a GLX error or a segfault).
        self._viewer_threads = [t for t in threading.enumerate() if t not in before]

    def _sync_viewer(self) -> None:
        if self._viewer.is_running():
            self._viewer.sync()
        else:
            self._viewer = None


__all__ = [
    "CAMERAS",
    "FAULTS",
    "READY_Q_RAD",
    "ContactInfo",
    "IKResult",
    "SimRobot",
    "solve_ik",
]
