"""RobotModel and robot profiles against independent oracles (finite differences, hand-derived formulas)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from armscale.shared.payload import Payload
from armscale.shared.profiles import ROBOTS_DIR, ProfileError, load_profile, load_profile_file, load_robot
from armscale.shared.robot_model import RobotModel, RobotModelError

ROBOTS = ("justina", "katana")
JUSTINA_URDF = ROBOTS_DIR / "justina.urdf"
KATANA_URDF = ROBOTS_DIR / "katana.urdf"


@pytest.fixture(scope="module")
def models() -> dict[str, tuple[object, RobotModel]]:
    out = {}
    for name in ROBOTS:
        profile = load_profile(name)
        out[name] = (profile, load_robot(profile))
    return out


def _random_state(robot: RobotModel, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lower = np.maximum(robot.lower_limit, -2.0)
    upper = np.minimum(robot.upper_limit, 2.0)
    q = rng.uniform(lower, upper)
    v = rng.normal(scale=1.0, size=robot.n)
    tau = rng.normal(scale=0.5, size=robot.n) * robot.effort_limit
    return q, v, tau


def _central_difference(fun, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for e in np.eye(x.size):
        cols.append((np.asarray(fun(x + eps * e)) - np.asarray(fun(x - eps * e))) / (2 * eps))
    return np.column_stack(cols)


# -- loading -------------------------------------------------------------------------------------


def test_justina_loads_with_seven_joints_and_gravity_along_x(models):
    profile, robot = models["justina"]
    assert robot.n == 7
    assert robot.model.nq == 7
    assert robot.joint_names == [f"la_{i}_joint" for i in range(1, 8)]
    np.testing.assert_allclose(robot.gravity, [9.81, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(robot.damping, np.full(7, 1.5))
    np.testing.assert_allclose(robot.effort_limit, profile.effort_limits)


def test_katana_loads_five_joints_with_fingers_locked(models):
    profile, robot = models["katana"]
    assert robot.n == 5
    assert robot.joint_names == [
        "katana_motor1_pan_joint",
        "katana_motor2_lift_joint",
        "katana_motor3_lift_joint",
        "katana_motor4_lift_joint",
        "katana_motor5_wrist_roll_joint",
    ]
    assert not any("finger" in name for name in robot.joint_names)
    np.testing.assert_allclose(robot.gravity, [0.0, 0.0, -9.81], atol=1e-12)
    np.testing.assert_allclose(robot.effort_limit, profile.effort_limits)


def test_katana_locked_fingers_keep_their_mass(models):
    """Locking welds the fingers to the gripper: the moving mass equals the full URDF's chain mass."""
    import pinocchio as pin

    _, robot = models["katana"]
    full = pin.buildModelFromUrdf(str(ROBOTS_DIR / "katana.urdf"))
    full_mass = sum(full.inertias[i].mass for i in range(1, full.njoints))
    reduced_mass = sum(robot.model.inertias[i].mass for i in range(1, robot.model.njoints))
    assert reduced_mass == pytest.approx(full_mass, rel=1e-12)


@pytest.mark.parametrize("name", ROBOTS)
def test_gravity_torque_is_gradient_of_potential_energy(models, name):
    """G(q) = ∂V/∂q with V = −Σ m_i g·c_i, c_i each link's CoM from forward kinematics."""
    import pinocchio as pin

    _, robot = models[name]
    q, _, _ = _random_state(robot, 1)

    def potential(x: np.ndarray) -> float:
        data = robot.model.createData()
        pin.forwardKinematics(robot.model, data, robot.configuration(x))
        energy = 0.0
        for i in range(1, robot.model.njoints):
            inertia = robot.model.inertias[i]
            com = data.oMi[i].act(inertia.lever)
            energy -= inertia.mass * float(robot.gravity @ com)
        return energy

    gradient = _central_difference(lambda x: np.array([potential(x)]), q)[0]
    np.testing.assert_allclose(robot.gravity_torque(q), gradient, rtol=1e-6, atol=1e-8)


# -- dynamics -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_and_inverse_dynamics_round_trip(models, name, seed):
    _, robot = models[name]
    q, v, tau = _random_state(robot, seed)
    a = robot.forward_dynamics(q, v, tau)
    np.testing.assert_allclose(robot.inverse_dynamics(q, v, a), tau, atol=1e-9)


@pytest.mark.parametrize("name", ROBOTS)
def test_damping_enters_forward_dynamics_as_minus_b_v(models, name):
    _, robot = models[name]
    q, v, tau = _random_state(robot, 3)
    undamped = robot.copy()
    undamped.damping = np.zeros(robot.n)
    expected = undamped.forward_dynamics(q, v, tau - robot.damping * v)
    np.testing.assert_allclose(robot.forward_dynamics(q, v, tau), expected, atol=1e-10)


@pytest.mark.parametrize("name", ROBOTS)
def test_mass_matrix_symmetric_and_consistent_with_rnea(models, name):
    _, robot = models[name]
    q, v, _ = _random_state(robot, 4)
    a = np.random.default_rng(5).normal(size=robot.n)
    M = robot.mass_matrix(q)
    np.testing.assert_array_equal(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    # RNEA is affine in a with slope M: τ(q, v, a) − τ(q, v, 0) = M a.
    np.testing.assert_allclose(
        robot.inverse_dynamics(q, v, a) - robot.inverse_dynamics(q, v, np.zeros(robot.n)), M @ a, atol=1e-10
    )
    # At rest RNEA is M a + G.
    np.testing.assert_allclose(
        robot.inverse_dynamics(q, np.zeros(robot.n), a), M @ a + robot.gravity_torque(q), atol=1e-10
    )


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("seed", [0, 1])
def test_forward_dynamics_derivatives_match_finite_differences(models, name, seed):
    _, robot = models[name]
    q, v, tau = _random_state(robot, seed)
    ddq_dq, ddq_dv, minv = robot.forward_dynamics_derivatives(q, v, tau)
    fd_q = _central_difference(lambda x: robot.forward_dynamics(x, v, tau), q)
    fd_v = _central_difference(lambda x: robot.forward_dynamics(q, x, tau), v)
    fd_tau = _central_difference(lambda x: robot.forward_dynamics(q, v, x), tau)
    np.testing.assert_allclose(ddq_dq, fd_q, rtol=1e-5, atol=1e-5 * np.abs(fd_q).max())
    np.testing.assert_allclose(ddq_dv, fd_v, rtol=1e-5, atol=1e-5 * np.abs(fd_v).max())
    inv_m = np.linalg.inv(robot.mass_matrix(q))
    np.testing.assert_allclose(minv, inv_m, rtol=1e-8, atol=1e-10 * np.abs(inv_m).max())
    np.testing.assert_allclose(minv, fd_tau, rtol=1e-5, atol=1e-6 * np.abs(inv_m).max())


# -- payload, kinematics, parameter error -----------------------------------------------------------


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("mass", [0.1, 0.75])
def test_payload_gravity_is_minus_mass_times_regressor(models, name, mass):
    profile, robot = models[name]
    q = np.array(profile.grasp_pose)
    offset = np.array(profile.grasp_offset)
    loaded = robot.with_payload(Payload(mass_kg=mass, frame=profile.grasp_frame, com_offset=profile.grasp_offset))
    extra = loaded.gravity_torque(q) - robot.gravity_torque(q)
    regressor = robot.payload_gravity_regressor(q, profile.grasp_frame, offset)
    assert np.linalg.norm(regressor) > 0.1
    np.testing.assert_allclose(extra, -mass * regressor, atol=1e-12)
    # The original model is untouched.
    np.testing.assert_allclose(robot.gravity_torque(q), load_robot(profile).gravity_torque(q), atol=0)


def test_payload_regressor_matches_hand_lever_on_justina(models):
    """Justina at home hangs along gravity (+x): 1 kg at the grasp point loads no joint."""
    profile, robot = models["justina"]
    regressor = robot.payload_gravity_regressor(np.zeros(7), profile.grasp_frame, np.array(profile.grasp_offset))
    np.testing.assert_allclose(regressor, np.zeros(7), atol=1e-12)


@pytest.mark.parametrize("name", ROBOTS)
def test_point_jacobian_matches_finite_differences(models, name):
    profile, robot = models[name]
    q, _, _ = _random_state(robot, 7)
    offset = np.array([0.03, -0.02, 0.05])
    jacobian = robot.point_jacobian(q, profile.grasp_frame, offset)
    fd = _central_difference(lambda x: robot.point_position(x, profile.grasp_frame, offset), q)
    np.testing.assert_allclose(jacobian, fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", ROBOTS)
def test_point_acceleration_matches_second_difference(models, name):
    """Along q(t) = q + v t + a t²/2 the point's classical acceleration is d²p/dt² at t = 0."""
    profile, robot = models[name]
    rng = np.random.default_rng(12)
    q = np.array(profile.grasp_pose)
    v, a = rng.normal(size=robot.n), rng.normal(size=robot.n)
    offset = np.array([0.03, -0.02, 0.05])

    def position(t: float) -> np.ndarray:
        return robot.point_position(q + v * t + 0.5 * a * t * t, profile.grasp_frame, offset)

    eps = 1e-4
    second = (position(eps) - 2 * position(0.0) + position(-eps)) / eps**2
    np.testing.assert_allclose(robot.point_acceleration(q, v, a, profile.grasp_frame, offset), second, atol=1e-6)


@pytest.mark.parametrize("name", ROBOTS)
def test_joint_axes_generate_the_point_jacobian(models, name):
    """For revolute joints, column j of the point Jacobian is axis_j × (p − origin_j)."""
    profile, robot = models[name]
    q, _, _ = _random_state(robot, 13)
    offset = np.array(profile.grasp_offset)
    point = robot.point_position(q, profile.grasp_frame, offset)
    jacobian = robot.point_jacobian(q, profile.grasp_frame, offset)
    for j, axis in enumerate(robot.joint_axes(q)):
        assert np.linalg.norm(axis.axis) == pytest.approx(1.0)
        np.testing.assert_allclose(jacobian[:, j], np.cross(axis.axis, point - axis.origin), atol=1e-12)


def test_gravity_given_in_a_rotated_base_frame_is_mapped_to_world(models):
    """Katana cut at joint 2's link, gravity given in that (rotated) frame, equals the full arm's last joints."""
    import pinocchio as pin

    profile, full = models["katana"]
    rotation = pin.rpy.rpyToMatrix(np.pi / 2, 0.0, 0.0)  # katana_motor2_lift_joint origin at q = 0
    g_world = np.array([0.0, 0.0, -9.81])
    sub = RobotModel(
        KATANA_URDF, "katana_motor2_lift_link", profile.tip_frame, rotation.T @ g_world, profile.locked_joints
    )
    assert sub.joint_names == full.joint_names[2:]
    np.testing.assert_allclose(sub.gravity, g_world, atol=1e-9)
    q = np.array([0.3, -0.5, 0.7])
    np.testing.assert_allclose(sub.gravity_torque(q), full.gravity_torque(np.r_[0.0, 0.0, q])[2:], atol=1e-9)


@pytest.mark.parametrize("name", ROBOTS)
def test_parameter_error_scales_gravity_exactly(models, name):
    _, robot = models[name]
    q, _, _ = _random_state(robot, 8)
    scaled = robot.with_parameter_error(0.2)
    np.testing.assert_allclose(scaled.gravity_torque(q), 1.2 * robot.gravity_torque(q), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(scaled.mass_matrix(q), 1.2 * robot.mass_matrix(q), rtol=1e-12, atol=1e-14)
    with pytest.raises(RobotModelError):
        robot.with_parameter_error(-1.0)


# -- continuous joints (nq != nv) ---------------------------------------------------------------------

L1, R1, M1 = 0.3, 0.12, 1.3
R2, M2 = 0.1, 0.7
G = 9.81

CONTINUOUS_URDF = f"""<?xml version="1.0"?>
<robot name="two_link">
  <link name="base"/>
  <link name="link1">
    <inertial><origin xyz="{R1} 0 0"/><mass value="{M1}"/>
      <inertia ixx="0.002" iyy="0.003" izz="0.004" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="{R2} 0 0"/><mass value="{M2}"/>
      <inertia ixx="0.001" iyy="0.002" izz="0.0015" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="tip"/>
  <joint name="j_cont" type="continuous">
    <parent link="base"/><child link="link1"/><axis xyz="0 1 0"/>
    <dynamics damping="0.2"/>
    <limit effort="20" velocity="10"/>
  </joint>
  <joint name="j_rev" type="revolute">
    <parent link="link1"/><child link="link2"/><origin xyz="{L1} 0 0"/><axis xyz="0 1 0"/>
    <dynamics damping="0.1"/>
    <limit effort="10" velocity="10" lower="-2.5" upper="2.5"/>
  </joint>
  <joint name="j_tip" type="fixed">
    <parent link="link2"/><child link="tip"/><origin xyz="0.2 0 0"/>
  </joint>
</robot>
"""


@pytest.fixture
def continuous_robot(tmp_path: Path) -> RobotModel:
    path = tmp_path / "two_link.urdf"
    path.write_text(CONTINUOUS_URDF)
    return RobotModel(path, "base", "tip", (0.0, 0.0, -G))


def test_continuous_joint_dimensions(continuous_robot):
    robot = continuous_robot
    assert robot.n == robot.model.nv == 2
    assert robot.model.nq == 3
    assert robot.joint_names == ["j_cont", "j_rev"]
    assert robot.lower_limit[0] == -math.inf and robot.upper_limit[0] == math.inf
    assert robot.lower_limit[1] == pytest.approx(-2.5) and robot.upper_limit[1] == pytest.approx(2.5)


def test_continuous_joint_configuration_is_cos_sin(continuous_robot):
    q = np.array([2.3, -0.7])
    np.testing.assert_allclose(continuous_robot.configuration(q), [math.cos(2.3), math.sin(2.3), -0.7], atol=1e-14)


def test_continuous_joint_dynamics_round_trip(continuous_robot):
    robot = continuous_robot
    rng = np.random.default_rng(11)
    for _ in range(3):
        q = rng.uniform(-4.0, 4.0, size=2)
        v = rng.normal(size=2)
        tau = rng.normal(size=2)
        a = robot.forward_dynamics(q, v, tau)
        np.testing.assert_allclose(robot.inverse_dynamics(q, v, a), tau, atol=1e-9)


def test_continuous_joint_gravity_matches_hand_derived_double_pendulum(continuous_robot):
    """Rotation about +y by q takes +x to (cos q, 0, −sin q): z = −r sin q, V = Σ m g z."""
    robot = continuous_robot
    for q1, q2 in [(0.0, 0.0), (0.4, -1.1), (2.9, 0.5), (-2.0, 2.2)]:
        g2 = -M2 * G * R2 * math.cos(q1 + q2)
        g1 = -G * (M1 * R1 + M2 * L1) * math.cos(q1) + g2
        np.testing.assert_allclose(robot.gravity_torque(np.array([q1, q2])), [g1, g2], atol=1e-12)


def test_continuous_joint_point_jacobian_matches_finite_differences(continuous_robot):
    robot = continuous_robot
    q = np.array([0.8, -0.4])
    offset = np.array([0.01, 0.02, 0.0])
    fd = _central_difference(lambda x: robot.point_position(x, "tip", offset), q)
    np.testing.assert_allclose(robot.point_jacobian(q, "tip", offset), fd, rtol=1e-6, atol=1e-9)


def test_continuous_joint_analytic_derivatives_match_finite_differences(continuous_robot):
    """Across the wrap too: at q = 3.1 a step of ±1e-6 stays on one side of π, the angle's chart is smooth."""
    robot = continuous_robot
    for q in (np.array([0.8, -0.4]), np.array([3.1, 1.2])):
        v, tau = np.array([0.3, -0.5]), np.array([0.2, 0.1])
        da_dq, da_dv, _ = robot.forward_dynamics_derivatives(q, v, tau)
        by_q = _central_difference(lambda x, v=v, tau=tau: robot.forward_dynamics(x, v, tau), q)
        by_v = _central_difference(lambda x, q=q, tau=tau: robot.forward_dynamics(q, x, tau), v)
        np.testing.assert_allclose(da_dq, by_q, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(da_dv, by_v, rtol=1e-5, atol=1e-6)


def test_continuous_joint_difference_takes_the_short_way_round(continuous_robot):
    robot = continuous_robot
    near_pi, past_pi = np.array([3.1, 0.5]), np.array([-3.1, 0.7])
    np.testing.assert_allclose(robot.difference(near_pi, past_pi), [2 * math.pi - 6.2, 0.2], atol=1e-12)
    turned = near_pi + np.array([2 * math.pi, 0.0])
    np.testing.assert_allclose(robot.difference(near_pi, turned), [0.0, 0.0], atol=1e-12)
    reached = robot.integrate(near_pi, np.array([0.1, 0.2]))
    np.testing.assert_allclose(reached, [3.2 - 2 * math.pi, 0.7], atol=1e-12)  # wrapped into (−π, π]
    np.testing.assert_allclose(robot.difference(near_pi, reached), [0.1, 0.2], atol=1e-12)


def test_revolute_only_difference_and_integrate_are_plain_arithmetic():
    robot = RobotModel(JUSTINA_URDF, "shoulders_left_link", "left_arm_grip_center", (9.81, 0, 0))
    q0, q1 = np.linspace(-1.0, 1.0, robot.n), np.linspace(0.3, -2.0, robot.n)
    assert np.array_equal(robot.difference(q0, q1), q1 - q0)
    assert np.array_equal(robot.integrate(q0, q1), q0 + q1)
    assert not robot.continuous.any()


# -- errors ----------------------------------------------------------------------------------------------


def test_missing_urdf(tmp_path):
    with pytest.raises(RobotModelError, match="URDF not found"):
        RobotModel(tmp_path / "nope.urdf", "a", "b", (0, 0, -9.81))


def test_unparsable_urdf(tmp_path):
    path = tmp_path / "broken.urdf"
    path.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(RobotModelError, match="cannot parse URDF"):
        RobotModel(path, "a", "a", (0, 0, -9.81))


def test_unknown_frame():
    with pytest.raises(RobotModelError, match="frame 'no_such_frame'"):
        RobotModel(JUSTINA_URDF, "shoulders_left_link", "no_such_frame", (9.81, 0, 0))


def test_tip_not_downstream_of_base():
    with pytest.raises(RobotModelError, match="not downstream"):
        RobotModel(JUSTINA_URDF, "left_arm_link5", "left_arm_link2", (9.81, 0, 0))


def test_locking_a_chain_joint():
    with pytest.raises(RobotModelError, match=r"la_3_joint.*cannot be locked"):
        RobotModel(JUSTINA_URDF, "shoulders_left_link", "left_arm_grip_center", (9.81, 0, 0), {"la_3_joint": 0.1})


def test_locking_an_unknown_joint():
    with pytest.raises(RobotModelError, match="not_a_joint"):
        RobotModel(KATANA_URDF, "katana_base_frame", "katana_gripper_tool_frame", (0, 0, -9.81), {"not_a_joint": 0.0})


def test_bad_gravity_and_effort_limits():
    with pytest.raises(RobotModelError, match="gravity"):
        RobotModel(JUSTINA_URDF, "shoulders_left_link", "left_arm_grip_center", (9.81, 0))
    with pytest.raises(RobotModelError, match="effort_limits"):
        RobotModel(JUSTINA_URDF, "shoulders_left_link", "left_arm_grip_center", (9.81, 0, 0), effort_limits=[1.0] * 6)


def test_unknown_frame_lookup_on_model(models):
    _, robot = models["justina"]
    with pytest.raises(RobotModelError, match="frame 'missing'"):
        robot.frame_id("missing")


# -- profiles ------------------------------------------------------------------------------------------------


def test_unknown_profile_lists_shipped_robots():
    with pytest.raises(ProfileError) as info:
        load_profile("nope")
    message = str(info.value)
    assert "nope" in message
    assert "justina" in message and "katana" in message


def _write_profile(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "custom.toml"
    path.write_text(text)
    return path


def _justina_profile_text() -> str:
    # The shipped profile, with relative paths still resolving beside the shipped URDF.
    return (ROBOTS_DIR / "justina.toml").read_text() + f'\nurdf_dir = "{ROBOTS_DIR.as_posix()}"\n'


def test_profile_copy_loads(tmp_path):
    profile = load_profile_file(_write_profile(tmp_path, _justina_profile_text()))
    assert profile.name == "custom"
    assert load_robot(profile).n == 7


def test_profile_with_unknown_key_fails_validation(tmp_path):
    path = _write_profile(tmp_path, _justina_profile_text() + "\nwheel_count = 4\n")
    with pytest.raises(ProfileError, match="wheel_count"):
        load_profile_file(path)


def test_profile_with_wrong_kp_length_fails_in_load_robot(tmp_path):
    text, count = re.subn(r"(?m)^kp = \[.*\]$", "kp = [37.0, 31.0, 24.0]", _justina_profile_text())
    assert count == 1
    profile = load_profile_file(_write_profile(tmp_path, text))
    assert len(profile.kp) == 3
    with pytest.raises(ProfileError, match="kp"):
        load_robot(profile)


def test_profile_with_negative_gain_fails_validation(tmp_path):
    text, count = re.subn(r"(?m)^kd = \[", "kd = [-1.0, ", _justina_profile_text())
    assert count == 1
    with pytest.raises(ProfileError, match="kd"):
        load_profile_file(_write_profile(tmp_path, text))
