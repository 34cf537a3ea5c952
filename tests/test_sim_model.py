"""The simulated Spot: model structure, kinematics against the joint table, servos, cameras, lifecycle, faults."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from camteleop.config import SimConfig, load_config
from camteleop.errors import CamTeleopError, ConfigError, DependencyError, InvalidInputError
from camteleop.geometry import Pose
from camteleop.robots import scenes, spot_model
from camteleop.robots.base import (
    STOW_Q_RAD,
    RobotDisconnectedError,
    RobotError,
    RobotState,
    SafeCommand,
    fraction_from_jaw_angle,
    jaw_angle_from_fraction,
)
from camteleop.robots.sim import READY_Q_RAD, SimRobot

mujoco = pytest.importorskip("mujoco")

# The Spot arm table (DESIGN.md section 5), repeated here so the model is checked against it independently.
TABLE = {  # name: (origin in parent, axis, lower, upper, effort, child mass)
    "sh0": ((0.292, 0, 0.188), "z", -2.61799, 3.14159, 90.9, 2.34),
    "sh1": ((0, 0, 0), "y", -3.14159, 0.523599, 181.8, 0.26),
    "el0": ((0.3385, 0, 0), "y", 0.0, 3.14159, 90.9, 0.725),
    "el1": ((0.4033, 0, 0.075), "x", -2.79253, 2.79253, 30.3, 0.725),
    "wr0": ((0, 0, 0), "y", -1.8326, 1.8326, 30.3, 0.98),
    "wr1": ((0, 0, 0), "x", -2.87979, 2.87979, 30.3, 0.785),
    "f1x": ((0.11745, 0, 0.01482), "y", -1.5708, 0.0, 15.3, 0.2),
}
ARM = ("sh0", "sh1", "el0", "el1", "wr0", "wr1")
HAND_FROM_WR1 = 0.19557
SMALL = SimConfig(camera_width=320, camera_height=240)


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def fk_body_T_hand(q: np.ndarray) -> np.ndarray:
    """Forward kinematics from the table alone (4x4 body_T_hand)."""
    t = np.eye(4)
    for name, angle in zip(ARM, q, strict=True):
        origin, axis = TABLE[name][0], TABLE[name][1]
        step = np.eye(4)
        step[:3, :3] = _rot(axis, angle)
        step[:3, 3] = origin
        t = t @ step
    hand = np.eye(4)
    hand[0, 3] = HAND_FROM_WR1
    return t @ hand


@pytest.fixture(scope="module")
def robot():
    r = SimRobot(SMALL)
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture()
def fresh(robot):
    robot.reset()
    return robot


def topdown(p_body, yaw=0.0) -> Pose:
    """Gripper pointing down, jaws closing along the horizontal direction ``yaw``."""
    x = np.array([0.0, 0.0, -1.0])
    z = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return Pose(np.column_stack([x, np.cross(z, x), z]), np.asarray(p_body, float))


# ---- model structure --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", scenes.scene_names())
def test_every_scene_compiles_with_named_objects(name):
    spec = scenes.get_scene(name)
    model = scenes.build_model(name, camera_width=320, camera_height=240)
    assert model.nu == 7 and model.opt.timestep == pytest.approx(0.002)
    for obj in spec.objects:
        body = model.body(obj.body_name)
        assert body.name.startswith("obj_")
        assert model.body_mass[body.id] == pytest.approx(obj.mass_kg)
        assert obj.label in ("chips_can", "bottle", "cup", "block")
    assert {model.camera(i).name for i in range(model.ncam)} == {"hand", "scene"}
    # Every collision geom is named with its group's prefix and carries that group's bit.
    for gid in range(model.ngeom):
        group = spot_model.geom_group(model, gid)
        if group is not None:
            assert model.geom(gid).name.startswith(spot_model.GROUP_PREFIX[group]), model.geom(gid).name


def test_tabletop_scene_contents():
    spec = scenes.get_scene("tabletop")
    labels = {o.label for o in spec.objects}
    assert {"chips_can", "bottle", "cup"} <= labels
    can = spec.object("chips_can")
    assert can.shapes[0].kind == "cylinder"
    assert 2 * can.shapes[0].size[0] == pytest.approx(0.075) and can.height_m == pytest.approx(0.23)
    assert spec.object("bottle").mass_kg == pytest.approx(0.5)
    kinds = {o.kind for o in spec.obstacles}
    assert {"table", "storage_box", "post", "shelf"} <= kinds
    box = next(o for o in spec.obstacles if o.kind == "storage_box")
    assert {s.part for s in box.shapes} == {"floor", "wall_front", "wall_back", "wall_left", "wall_right"}


def test_arm_and_gripper_use_only_capsules_and_spheres(robot):
    m = robot.model
    allowed = {mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE}
    names = spot_model.geom_names(m, "arm") + spot_model.geom_names(m, "gripper")
    assert len(names) >= 8
    for name in names:
        assert int(m.geom(name).type[0]) in allowed, name
    pads = [n for n in spot_model.geom_names(m, "gripper") if "pad" in n]
    assert len(pads) == 4 and all(m.geom(n).friction[0] >= 1.0 for n in pads)
    objects = spot_model.geom_names(m, "objects", exclude=["obj_chips_can"])
    assert objects and not any(n.startswith("obj_chips_can") for n in objects)
    with pytest.raises(InvalidInputError, match="choose one of"):
        spot_model.geom_names(m, "wheels")


def test_body_and_standing_legs_match_the_design(robot):
    m, d = robot.model, robot.data
    body = m.geom("body_box")
    assert 2 * body.size == pytest.approx([0.85, 0.24, 0.18])
    assert d.geom_xpos[body.id] == pytest.approx([0, 0, 0.52])
    for leg in ("fl", "fr", "hl", "hr"):
        upper, lower, foot = (m.geom(f"leg_{leg}_{part}") for part in ("upper", "lower", "foot"))
        assert 2 * upper.size[1] == pytest.approx(0.32, abs=1e-5) and 2 * lower.size[1] == pytest.approx(0.34, abs=1e-5)
        assert d.geom_xpos[foot.id][2] - foot.size[0] == pytest.approx(0.0, abs=1e-6)  # standing on the floor
        hip = m.geom(f"leg_{leg}_hip")
        axis = d.geom_xmat[hip.id].reshape(3, 3)[:, 2] * hip.size[1]
        ends = [np.abs(d.geom_xpos[hip.id] + sign * axis - [0, 0, 0.52]) for sign in (1, -1)]
        assert min(np.linalg.norm(e - [0.298, 0.055, 0.0]) for e in ends) < 1e-6  # the hip joint


def test_joint_limits_efforts_and_masses_match_the_table(robot):
    m = robot.model
    for name, (_, _, lower, upper, effort, mass) in TABLE.items():
        j = m.joint(name)
        assert j.range == pytest.approx([lower, upper])
        assert m.jnt_actfrcrange[j.id] == pytest.approx([-effort, effort])
        assert m.body_mass[m.jnt_bodyid[j.id]] == pytest.approx(mass)
        a = m.actuator(name)
        assert a.ctrlrange == pytest.approx([lower, upper])
        if name != "f1x":  # the jaw servo's own cap is the (lower) grip torque
            assert a.forcerange == pytest.approx([-effort, effort])
    assert 0 < m.actuator("f1x").forcerange[1] <= TABLE["f1x"][4]
    stow = np.array(STOW_Q_RAD)
    lo, hi = m.jnt_range[:6, 0], m.jnt_range[:6, 1]
    assert np.all(stow >= lo) and np.all(stow <= hi)


# ---- kinematics ---------------------------------------------------------------------------------------------

def test_hand_at_zero_is_where_the_table_puts_it(fresh):
    fresh.set_arm_qpos(np.zeros(6))
    hand = fresh.state().body_T_hand
    # sh0 origin + (0.3385 + 0.4033 + 0.19557, 0, 0.075)
    assert hand.translation == pytest.approx([1.22937, 0.0, 0.263], abs=1e-6)
    assert hand.rotation == pytest.approx(np.eye(3), abs=1e-9)


def test_hand_pose_matches_independent_forward_kinematics(fresh):
    rng = np.random.default_rng(7)
    lo = np.array([TABLE[n][2] for n in ARM])
    hi = np.array([TABLE[n][3] for n in ARM])
    for _ in range(25):
        q = rng.uniform(lo, hi)
        fresh.set_arm_qpos(q)
        expected = fk_body_T_hand(q)
        got = fresh.state().body_T_hand
        assert got.translation == pytest.approx(expected[:3, 3], abs=1e-6)
        assert got.rotation == pytest.approx(expected[:3, :3], abs=1e-6)


def test_stow_pose_is_collision_free(fresh):
    fresh.set_arm_qpos(STOW_Q_RAD, 0.0)
    fresh.advance(0.5)
    robot_groups = {"arm", "gripper"}
    touching = [c for c in fresh.contacts() if {c.group1, c.group2} & robot_groups]
    assert touching == []
    assert fresh.state().q_arm_rad == pytest.approx(STOW_Q_RAD, abs=1e-3)
    # Also the pairs the physics does not check (self-collision) and clearance to the body.
    m, d = fresh.model, fresh.data
    pairs = list(spot_model.ARM_SELF_COLLISION_PAIRS)
    pairs += [(a, b) for a in spot_model.geom_names(m, "arm") + spot_model.geom_names(m, "gripper")
              for b in spot_model.geom_names(m, "body") + spot_model.geom_names(m, "legs")]
    for a, b in pairs:
        dist = mujoco.mj_geomDistance(m, d, m.geom(a).id, m.geom(b).id, 0.5, None)
        assert dist > 0.005, (a, b, dist)


# ---- servos -------------------------------------------------------------------------------------------------

def test_position_servos_track_a_step_within_a_degree(fresh):
    fresh.set_arm_qpos(READY_Q_RAD, 0.5)
    target = np.array(READY_Q_RAD) + np.array([0.4, 0.3, -0.4, 0.5, 0.4, -0.5])
    sent = fresh.command(SafeCommand(target, 0.2, fresh.time_s))
    assert sent.q_arm_rad == pytest.approx(target)
    fresh.advance(1.0)
    state = fresh.state()
    assert np.degrees(np.abs(state.q_arm_rad - target)).max() < 1.0
    assert np.abs(state.qd_arm_rad_s).max() < 0.05
    assert state.gripper_open_fraction == pytest.approx(0.2, abs=0.02)
    assert state.holding is False
    expected = fk_body_T_hand(state.q_arm_rad)
    assert state.body_T_hand.translation == pytest.approx(expected[:3, 3], abs=1e-6)


def test_a_lagging_arm_stays_on_the_joint_path_it_was_sent_along(fresh):
    """Every servo trails a ramp by the same time, so the lagging arm is where its command was a moment ago: on the
    path the safety layer checked. (Servos lagging by 0.03-0.1 s cut a path's corners into the margin.)"""
    fresh.set_arm_qpos(READY_Q_RAD, 0.0)
    speed = np.array([0.6, -0.5, 0.7, 0.9, -0.8, 0.9])  # rad/s, within the joint speed limits
    q0 = np.array(READY_Q_RAD)
    lags, off_path = [], []
    for k in range(1, 81):  # 0.8 s of 10 ms ticks, as the safety layer sends them
        fresh.command(SafeCommand(q0 + speed * (k * 0.01), 0.0, fresh.time_s))
        fresh.advance(0.01)
        if k >= 40:  # past the start-up transient
            behind = q0 + speed * (k * 0.01) - fresh.state().q_arm_rad
            lags.append(behind / speed)
            along = float(behind @ speed) / float(speed @ speed)
            off_path.append(float(np.linalg.norm(behind - along * speed)))
    lag_s = np.mean(lags, axis=0)
    assert np.all((lag_s > 0.02) & (lag_s < 0.1)), lag_s
    assert np.ptp(lag_s) < 0.01, lag_s  # the same for all six joints
    assert max(off_path) < 0.005  # rad off the commanded line (0.04 with the old 0.03-0.1 s lags)


def test_command_clips_to_joint_limits_and_says_so(fresh):
    q = np.array(READY_Q_RAD)
    cmd = SafeCommand(q, 1.0, 0.0, clamped=("speed",))
    assert fresh.command(cmd) is cmd  # nothing to clip: sent as is
    q_bad = q.copy()
    q_bad[1] = 1.0  # above sh1's 0.523599 limit
    sent = fresh.command(SafeCommand(q_bad, 1.0, 0.0, clamped=("speed",)))
    assert sent.q_arm_rad[1] == pytest.approx(0.523599)
    assert sent.clamped == ("speed", "sim_joint_limit:sh1")
    assert fresh.data.ctrl[1] == pytest.approx(0.523599)


def test_stop_holds_the_current_pose(fresh):
    fresh.set_arm_qpos(READY_Q_RAD, 1.0)
    fresh.command(SafeCommand(np.array(READY_Q_RAD) + 0.5, 1.0, 0.0))
    fresh.advance(0.1)
    fresh.stop()
    held = fresh.state().q_arm_rad
    fresh.advance(0.5)
    moved = fresh.state().q_arm_rad - held
    assert np.abs(moved).max() < 0.1  # it was moving at up to ~2 rad/s; it stops within a few cm


@pytest.mark.parametrize("start, goal", [(1.0, 0.0), (0.0, 1.0)])
def test_the_jaw_swings_at_a_grippers_pace(fresh, start, goal):
    # A jaw that slams shut knocks a bottle over by its neck; one that flies open kicks what it lets go.
    fresh.set_arm_qpos(READY_Q_RAD, start)
    fresh.command(SafeCommand(READY_Q_RAD, goal, fresh.time_s))
    angles = []
    for _ in range(150):  # 1.5 s in 10 ms ticks
        fresh.advance(0.01)
        angles.append(jaw_angle_from_fraction(fresh.state().gripper_open_fraction))
    speed = np.abs(np.diff(angles)) / 0.01
    assert speed.max() < 3.5  # rad/s
    arrived = np.flatnonzero(np.abs(np.array(angles) - jaw_angle_from_fraction(goal)) < 0.05)
    assert arrived.size and 0.4 <= (arrived[0] + 1) * 0.01 <= 1.0  # the whole stroke in 0.4-1.0 s


def test_gripper_fraction_maps_to_the_jaw_range():
    assert jaw_angle_from_fraction(1.0) == pytest.approx(-1.5708)
    assert jaw_angle_from_fraction(0.0) == 0.0
    assert fraction_from_jaw_angle(-0.7854) == pytest.approx(0.5)
    assert fraction_from_jaw_angle(0.3) == 0.0


# ---- cameras ------------------------------------------------------------------------------------------------

def test_hand_camera_depth_sees_the_table_and_an_object_where_projected(fresh):
    block = fresh.object_pose("block").translation
    table_z = scenes.TABLE_TOP_Z_M - spot_model.BODY_HEIGHT_M
    # Look straight down from 0.35 m above the table, 6 cm beside the block.
    q = fresh.solve_ik(topdown([block[0] - 0.06, block[1], table_z + 0.35]), [0, -0.5, 1.8, 0, 0.3, 0])
    assert q.converged
    fresh.set_arm_qpos(q.q_arm_rad, 1.0)
    frame = fresh.rgbd_frame("hand")
    assert frame.color.shape == (240, 320, 3) and frame.color.std() > 10
    body_T_cam = fresh.body_T_camera("hand")
    assert body_T_cam.rotation[:, 2] == pytest.approx([0, 0, -1], abs=1e-3)  # optical axis points down
    h, w = frame.depth_m.shape
    centre = np.nanmedian(frame.depth_m[h // 2 - 3:h // 2 + 3, w // 2 - 3:w // 2 + 3])
    assert centre == pytest.approx(body_T_cam.translation[2] - table_z, abs=0.005)
    # Project the block's top centre into the image: the depth there is the distance to the block top.
    top = block + np.array([0.0, 0.0, 0.05])
    p_cam = body_T_cam.inverse().apply(top)
    u, v = frame.intrinsics.project(p_cam)
    assert 0 <= u < w and 0 <= v < h
    at_block = np.nanmedian(frame.depth_m[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2])
    assert at_block == pytest.approx(p_cam[2], abs=0.005)
    assert at_block < centre - 0.04
    # Back-projection of a table pixel lands on the table plane.
    p_body = body_T_cam.apply(frame.intrinsics.deproject(w * 0.5, h * 0.2, float(frame.depth_m[int(h * 0.2), w // 2])))
    assert p_body[2] == pytest.approx(table_z, abs=0.005)


def test_scene_camera_renders_the_robot(fresh):
    rgb, depth = fresh.render("scene", depth=True)
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8 and rgb.std() > 20
    assert depth is not None and depth.dtype == np.float32
    cam = np.array(scenes.get_scene("tabletop").camera_pos_m)
    body_dist = np.linalg.norm(cam - [0, 0, spot_model.BODY_HEIGHT_M])
    valid = depth[np.isfinite(depth)]
    assert valid.min() > 0.5 and valid.min() < body_dist
    rgb2, none = fresh.render("scene")
    assert none is None and np.array_equal(rgb, rgb2)  # nothing moved: same image
    with pytest.raises(InvalidInputError, match="choose one of"):
        fresh.render("belly")


def test_camera_intrinsics_match_the_hand_camera_fov(robot):
    intr = robot.camera_intrinsics("hand")
    vfov = 2 * np.degrees(np.arctan(intr.height / 2 / intr.fy))
    hfov = 2 * np.degrees(np.arctan(intr.width / 2 / intr.fx))
    assert vfov == pytest.approx(46.4, abs=0.01)
    assert hfov == pytest.approx(60.2, abs=1.0)


# ---- lifecycle, faults, validation ----------------------------------------------------------------------------

def test_lifecycle_and_context_manager():
    r = SimRobot(SimConfig(scene="empty", initial_pose="ready"))
    assert not r.is_connected
    with pytest.raises(RobotDisconnectedError, match="connect"):
        r.state()
    with r as same:
        assert same is r and r.is_connected
        assert r.state().q_arm_rad == pytest.approx(READY_Q_RAD)
        assert r.object_names == ()
    assert not r.is_connected
    r.disconnect()  # idempotent
    with pytest.raises(RobotDisconnectedError):
        r.command(SafeCommand(READY_Q_RAD, 0.0, 0.0))


def test_unresponsive_fault_raises_and_clears(fresh):
    fresh.set_arm_qpos(READY_Q_RAD, 1.0)
    fresh.simulate_fault("unresponsive")
    with pytest.raises(RobotDisconnectedError, match="unresponsive"):
        fresh.state()
    with pytest.raises(RobotDisconnectedError):
        fresh.command(SafeCommand(STOW_Q_RAD, 0.0, 0.0))
    fresh.advance(0.2)  # physics goes on: the arm holds its last target
    fresh.clear_fault()
    assert fresh.state().q_arm_rad == pytest.approx(READY_Q_RAD, abs=1e-3)
    with pytest.raises(InvalidInputError, match="choose one of"):
        fresh.simulate_fault("meltdown")


def test_estop_fault_drops_the_arm_and_refuses_commands(fresh):
    fresh.set_arm_qpos(READY_Q_RAD, 1.0)
    z0 = fresh.state().body_T_hand.translation[2]
    fresh.simulate_fault("estop")
    with pytest.raises(RobotError, match="e-stop"):
        fresh.command(SafeCommand(READY_Q_RAD, 0.0, 0.0))
    fresh.advance(0.3)
    assert fresh.state().body_T_hand.translation[2] < z0 - 0.05  # motors off: it falls
    fresh.clear_fault()
    fresh.advance(0.5)
    held = fresh.state().q_arm_rad
    fresh.advance(0.5)
    assert fresh.state().q_arm_rad == pytest.approx(held, abs=0.01)  # servos back on, holding


def test_bad_inputs_raise_clear_errors(robot):
    good = np.zeros(6)
    for bad in ([0.0] * 5, [np.nan] * 6, "abc"):
        with pytest.raises(InvalidInputError, match="q_arm_rad"):
            SafeCommand(bad, 0.5, 0.0)
    for frac in (-0.1, 1.5, float("nan")):
        with pytest.raises(InvalidInputError, match="gripper_open_fraction"):
            SafeCommand(good, frac, 0.0)
    with pytest.raises(InvalidInputError, match="t_s"):
        SafeCommand(good, 0.5, float("inf"))
    with pytest.raises(InvalidInputError):
        RobotState(good, 0.5, "not a pose", 0.0)  # type: ignore[arg-type]
    cmd = SafeCommand(good, 0.5, 0.0)
    with pytest.raises(ValueError, match="read-only"):
        cmd.q_arm_rad[0] = 1.0
    assert issubclass(RobotDisconnectedError, CamTeleopError)
    with pytest.raises(ConfigError, match="tabletop"):
        SimRobot(SimConfig(scene="moon"))
    with pytest.raises(InvalidInputError, match="chips_can"):
        robot.object_pose("banana")
    with pytest.raises(InvalidInputError, match="joint limits"):
        robot.set_arm_qpos([0, 1.0, 0, 0, 0, 0])
    with pytest.raises(InvalidInputError):
        robot.advance(float("nan"))


def test_sim_config_section():
    cfg = load_config(overrides=["sim.scene=cluttered", "sim.initial_pose=ready"])
    assert cfg.sim.scene == "cluttered" and cfg.sim.timestep_s == 0.002
    with pytest.raises(ConfigError, match=r"sim\.initial_pose"):
        load_config(overrides=["sim.initial_pose=dance"])


def test_object_pose_is_in_the_body_frame(fresh):
    spec = scenes.get_scene("tabletop").object("chips_can")
    pose = fresh.object_pose("obj_chips_can")
    expected = np.array(spec.pos_m) - [0, 0, spot_model.BODY_HEIGHT_M]
    assert pose.translation == pytest.approx(expected, abs=1e-3)
    fresh.advance(0.5)
    assert fresh.object_pose("chips_can").translation == pytest.approx(expected, abs=2e-3)  # resting, stable


# ---- headless GL back ends ----------------------------------------------------------------------------------

_RENDER_SNIPPET = textwrap.dedent("""
    from camteleop.config import SimConfig
    from camteleop.errors import DependencyError
    from camteleop.robots.sim import SimRobot
    r = SimRobot(SimConfig(scene="empty", camera_width=64, camera_height=48))
    r.connect()
    try:
        rgb, _ = r.render("scene")
        import os
        print("OK", os.environ["MUJOCO_GL"], int(rgb.std() > 1))
    except DependencyError as exc:
        print("DEP", exc)
    r.disconnect()
""")


def _run_snippet(env_overrides: dict[str, str | None]) -> str:
    env = dict(os.environ)
    for key, value in env_overrides.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    out = subprocess.run([sys.executable, "-c", _RENDER_SNIPPET], env=env, capture_output=True, text=True,
                         timeout=120)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith(("OK", "DEP"))]
    return lines[-1] if lines else out.stdout[-1000:] + out.stderr[-2000:]


def test_egl_failure_falls_back_to_osmesa():
    line = _run_snippet({"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "MUJOCO_EGL_DEVICE_ID": "99"})
    assert line == "OK osmesa 1"


def test_no_usable_gl_names_the_system_packages():
    line = _run_snippet({"MUJOCO_GL": "glfw", "PYOPENGL_PLATFORM": None, "DISPLAY": None,
                         "WAYLAND_DISPLAY": None})
    assert line.startswith("DEP") and "libegl1" in line and "libosmesa6" in line


def test_dependency_error_is_a_camteleop_error():
    assert issubclass(DependencyError, CamTeleopError)
