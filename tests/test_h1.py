"""Tests of the torque-controlled Unitree H1 tasks (envs/h1.py, envs/assets/h1/)."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import re
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from dm_control.utils import rewards
from gymnasium.utils.env_checker import check_env

import envs
from envs import EnvError, h1
from envs.energy import EnergyError

TASKS = ("stand", "walk", "run", "sit_simple")
KEYFRAME = np.array([0, 0, 0.98, 1, 0, 0, 0, 0, 0, -0.4, 0.8, -0.4, 0, 0, -0.4, 0.8, -0.4] + [0] * 9, dtype=float)
# Unitree's torque limits (N m), as listed in the issue / FACTS §4
LIMITS = {
    "left_hip_yaw": 200, "left_hip_roll": 200, "left_hip_pitch": 200, "left_knee": 300, "left_ankle": 40,
    "right_hip_yaw": 200, "right_hip_roll": 200, "right_hip_pitch": 200, "right_knee": 300, "right_ankle": 40,
    "torso": 200,
    "left_shoulder_pitch": 40, "left_shoulder_roll": 40, "left_shoulder_yaw": 18, "left_elbow": 18,
    "right_shoulder_pitch": 40, "right_shoulder_roll": 40, "right_shoulder_yaw": 18, "right_elbow": 18,
}


def _name(m, obj, i):
    return mujoco.mj_id2name(m, obj, i)


def _model(task="stand"):
    return mujoco.MjModel.from_xml_path(str(h1.ASSETS / h1._MODEL_FILES[task]))


def _tol_gauss(d, margin, value_at_margin=0.1):
    """Closed-form gaussian tolerance outside the bounds (distance d)."""
    return value_at_margin ** ((d / margin) ** 2)


# ----------------------------------------------------------------------------- model
@pytest.mark.parametrize("task", ["stand", "sit_simple"])
def test_model_dims_mass_and_options(task):
    m = _model(task)
    assert (m.nq, m.nv, m.nu) == (26, 25, 19)
    pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
    assert abs(m.body_subtreemass[pelvis] - 51.437) < 0.01
    assert m.opt.timestep == 0.002
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert (m.opt.iterations, m.opt.ls_iterations) == (100, 50)
    assert m.nmesh == 0 and not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH)  # primitives only
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
    np.testing.assert_array_equal(m.key_qpos[key], KEYFRAME)
    # 21 robot bodies (+ world, + chair for sit_simple)
    assert m.nbody == 21 + (task == "sit_simple")
    if task == "stand":
        assert abs(m.body_mass.sum() - 51.437) < 0.01


def test_unitree_numbers_where_humanoidbench_differs():
    """The two documented departures from HumanoidBench's h1_pos.xml keep Unitree's values."""
    m = _model()
    for side in ("left", "right"):
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{side}_hip_pitch")
        np.testing.assert_array_equal(m.jnt_range[j], [-1.57, 1.57])  # HumanoidBench: (-3.14, 2.53)
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{side}_ankle_link")
        assert m.body_mass[b] == 0.446  # HumanoidBench: 0.552448
    assert np.all(m.dof_damping[6:] == 1.0) and np.all(m.dof_armature[6:] == 0.1)


def test_sites_and_sensor():
    m = _model()
    def site(name):
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
        assert i >= 0, name
        return _name(m, mujoco.mjtObj.mjOBJ_BODY, m.site_bodyid[i]), m.site_pos[i]
    body, pos = site("head"); assert body == "torso_link"; np.testing.assert_allclose(pos, [0, 0, 0.7])
    body, pos = site("imu"); assert body == "torso_link"; np.testing.assert_allclose(pos, [-0.04452, -0.01891, 0.27756])
    body, pos = site("left_foot"); assert body == "left_ankle_link"; np.testing.assert_allclose(pos, [0, 0, -0.05])
    body, pos = site("right_foot"); assert body == "right_ankle_link"; np.testing.assert_allclose(pos, [0, 0, -0.05])
    body, pos = site("com"); assert body == "pelvis"; np.testing.assert_allclose(pos, [0, 0, 0])
    s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "pelvis_subtreelinvel")
    assert m.sensor_type[s] == mujoco.mjtSensor.mjSENS_SUBTREELINVEL
    assert _name(m, mujoco.mjtObj.mjOBJ_BODY, m.sensor_objid[s]) == "pelvis"


def test_torque_limits_and_actuator_order():
    m = _model()
    names = [_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    assert tuple(names) == h1.JOINT_NAMES == tuple(LIMITS)
    for i, name in enumerate(names):
        assert _name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0]) == name
        # a plain motor: force = 1 * ctrl, no bias, ctrl clamped to +-limit
        assert m.actuator_gainprm[i, 0] == 1 and not np.any(m.actuator_biasprm[i])
        assert m.actuator_gear[i, 0] == 1 and m.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_NONE
        assert m.actuator_ctrllimited[i]
        np.testing.assert_array_equal(m.actuator_ctrlrange[i], [-LIMITS[name], LIMITS[name]])
    np.testing.assert_array_equal(h1.TORQUE_LIMITS, [LIMITS[n] for n in names])
    # joint i of qpos/qvel (after the free joint) is actuator i
    for i, name in enumerate(names):
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert m.jnt_qposadr[j] == 7 + i and m.jnt_dofadr[j] == 6 + i


def test_action_maps_to_torque_and_energy():
    env = h1.make("stand", seed=0)
    env.reset()
    a = np.linspace(-1.5, 1.5, 19)  # out-of-range entries are clipped
    _, _, _, _, info = env.step(a)
    tau = np.clip(a, -1, 1) * h1.TORQUE_LIMITS
    np.testing.assert_allclose(env.data.ctrl, tau)
    np.testing.assert_allclose(env.data.actuator_force, tau)
    # constant torque inside the step: the substep average is sum |tau|
    assert info["energy"] == pytest.approx(np.abs(tau).sum(), rel=1e-12)
    assert info["energy_abs_torque"] == info["energy"]
    assert np.all(env.model.actuator_gear[:, 0] == 1.0)  # H1: gear 1, torque == actuator force
    assert info["energy_abs_actuator_force"] == info["energy_abs_torque"]
    w = np.arange(1.0, 20.0)
    envw = h1.make("stand", seed=0, energy="mech_power", energy_weights=w)
    envw.reset()
    _, _, _, _, infow = envw.step(a)
    assert infow["energy_abs_torque"] == pytest.approx(np.abs(tau) @ w, rel=1e-12)
    assert infow["energy"] == infow["energy_mech_power"] > 0


def test_step_is_plain_mj_step_and_mech_power_per_substep():
    """The env's substeps reproduce FRAME_SKIP plain mj_step calls; mech power is averaged over them."""
    env = h1.make("walk", seed=1)
    env.reset()
    rng = np.random.default_rng(0)
    m = env.model
    ref = mujoco.MjData(m)
    for _ in range(5):
        a = rng.uniform(-1, 1, 19)
        mujoco.mj_copyData(ref, m, env.data)
        ref.ctrl[:] = a * h1.TORQUE_LIMITS
        mech = []
        for _ in range(h1.FRAME_SKIP):
            mujoco.mj_step(m, ref)
            mech.append(np.abs(ref.actuator_force * ref.actuator_velocity).sum())
        obs, _, _, _, info = env.step(a)
        np.testing.assert_array_equal(env.data.qpos, ref.qpos)
        np.testing.assert_array_equal(env.data.qvel, ref.qvel)
        assert info["energy_mech_power"] == pytest.approx(np.mean(mech), rel=1e-12)


def _reference_dir():
    here = Path(__file__).resolve().parents[1]
    for cand in (here / "shared" / "reference", here.parent / "shared" / "reference"):
        if (cand / "robots" / "h1" / "h1.xml").exists():
            return cand
    return None


@pytest.mark.skipif(_reference_dir() is None, reason="Unitree reference model (shared/reference) not available")
def test_same_dynamics_as_unitree_model_without_meshes():
    """Our h1.xml against Unitree's file with its visual meshes removed: identical numbers and trajectory."""
    ref = (_reference_dir() / "robots" / "h1" / "h1.xml").read_text()
    ref = re.sub(r'<mesh file="[^"]*"/>', "", ref)
    ref = re.sub(r'<geom class="visual"[^>]*/>', "", ref).replace('meshdir="assets"', "")
    ref = ref.replace("</worldbody>", '<geom size="0 0 0.05" type="plane"/></worldbody>', 1)
    ref = ref.replace("</mujoco>", '<option timestep="0.002" solver="Newton" iterations="100" ls_iterations="50"/>'
                      '</mujoco>')
    mr, mo = mujoco.MjModel.from_xml_string(ref), _model()
    for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "body_quat", "jnt_range",
              "jnt_axis", "dof_damping", "dof_armature", "actuator_ctrlrange", "geom_size", "geom_pos",
              "geom_quat", "geom_type", "geom_bodyid", "geom_contype", "geom_conaffinity", "geom_friction"):
        np.testing.assert_array_equal(getattr(mr, f), getattr(mo, f), err_msg=f)
    dr, do = mujoco.MjData(mr), mujoco.MjData(mo)
    dr.qpos[:] = do.qpos[:] = KEYFRAME
    rng = np.random.default_rng(0)
    for t in range(300):
        if t % 10 == 0:
            dr.ctrl[:] = do.ctrl[:] = rng.uniform(-0.3, 0.3, 19) * h1.TORQUE_LIMITS
        mujoco.mj_step(mr, dr)
        mujoco.mj_step(mo, do)
    np.testing.assert_array_equal(dr.qpos, do.qpos)


# ----------------------------------------------------------------------------- falling / termination
@pytest.mark.parametrize("task", TASKS)
def test_zero_torque_falls_and_terminates_at_task_height(task):
    env = h1.make(task, seed=0)
    obs, _ = env.reset()
    thr = {"stand": 0.2, "walk": 0.2, "run": 0.2, "sit_simple": 0.5}[task]
    zs = [obs[2]]
    terminated = truncated = False
    while not (terminated or truncated):
        obs, r, terminated, truncated, info = env.step(np.zeros(19))
        assert np.all(np.isfinite(obs)) and "physics_unstable" not in info
        assert info["energy"] == 0.0
        zs.append(obs[2])
        # termination fires exactly when the pelvis is below the task's height
        assert terminated == bool(env.data.qpos[2] < thr)
    assert terminated and not truncated and len(zs) - 1 < 200  # falls within 4 s
    assert zs[-1] < thr <= min(zs[:-1])
    if task != "sit_simple":
        # the stand/walk/run episode survives pelvis heights in [0.2, 0.5) that end sit_simple
        assert any(0.2 <= z < 0.5 for z in zs[:-1])
    # stable: the fallen robot comes to rest without MuJoCo warnings
    for _ in range(1500):
        mujoco.mj_step(env.model, env.data)
    assert sum(w.number for w in env.data.warning) == 0
    assert np.abs(env.data.qvel).max() < 0.5 and env.data.qpos[2] < 0.5


def test_time_limit_truncates_at_1000_steps():
    env = h1.make("stand", seed=0)
    env.reset()
    env.model.opt.gravity[:] = 0.0  # floats: never terminates
    for t in range(1, 1001):
        _, _, terminated, truncated, _ = env.step(np.zeros(19))
        assert not terminated
        assert truncated == (t == 1000)


def test_divergence_terminates_with_finite_obs_and_zero_reward(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working directory
    env = h1.make("stand", seed=0)
    env.reset()
    _, _, terminated, _, info = env.step(np.zeros(19))
    assert not terminated and "physics_unstable" not in info
    env.data.qvel[:] = 1e20  # blows up on the next substep
    obs, r, terminated, truncated, info = env.step(np.zeros(19))
    assert terminated and not truncated and info["physics_unstable"] is True
    assert np.all(np.isfinite(obs)) and r == 0.0 and info["reward_hb"] == 0.0
    obs, _ = env.reset()
    _, _, terminated, _, info = env.step(np.zeros(19))
    assert not terminated and "physics_unstable" not in info


# ----------------------------------------------------------------------------- reward factors
def _set_state(env, z=0.98, tilt=0.0, xy=(0.0, 0.0), qvel_lin=(0.0, 0.0, 0.0)):
    """Upright-or-tilted (about y) robot with all joints at zero, translating with ``qvel_lin``."""
    d = env.data
    d.qpos[:] = 0.0
    d.qpos[:3] = (xy[0], xy[1], z)
    d.qpos[3:7] = (math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0)
    d.qvel[:] = 0.0
    d.qvel[:3] = qvel_lin
    d.ctrl[:] = 0.0
    mujoco.mj_forward(env.model, d)
    return env.reward_terms()


def test_standing_factor_at_and_below_the_bar():
    env = h1.make("stand")
    env.reset()
    # torso link origin = pelvis origin; head site 0.7 above it
    for head in (1.65, 1.80, 1.65 - 1.65 / 4, 1.30, 0.9):
        terms = _set_state(env, z=head - 0.7)
        assert env.head_height() == pytest.approx(head, abs=1e-12)
        ref = rewards.tolerance(head, bounds=(1.65, float("inf")), margin=1.65 / 4)
        assert terms["standing"] == pytest.approx(ref, abs=1e-12)
        expect = 1.0 if head >= 1.65 else _tol_gauss(1.65 - head, 1.65 / 4)
        assert terms["standing"] == pytest.approx(expect, rel=1e-9)
    assert _set_state(env, z=1.65 - 1.65 / 4 - 0.7)["standing"] == pytest.approx(0.1)


@pytest.mark.parametrize("task", TASKS)
def test_upright_factor_upright_and_tilted(task):
    env = h1.make(task)
    env.reset()
    bound, margin = (0.95, 0.9) if task == "sit_simple" else (0.9, 1.9)
    for tilt in (0.0, 0.3, math.pi / 3, math.pi / 2, 2.0, math.pi):
        terms = _set_state(env, z=1.2, tilt=tilt)
        zz = math.cos(tilt)
        assert env.torso_upright() == pytest.approx(zz, abs=1e-12)
        ref = rewards.tolerance(zz, bounds=(bound, float("inf")), sigmoid="linear", margin=margin,
                                value_at_margin=0)
        assert terms["upright"] == pytest.approx(ref, abs=1e-12)
        expect = 1.0 if zz >= bound else max(0.0, 1.0 - (bound - zz) / margin)
        assert terms["upright"] == pytest.approx(expect, abs=1e-9)
    assert _set_state(env, tilt=math.pi / 3)["upright"] < 1.0 < 1.0 + _set_state(env)["upright"]


@pytest.mark.parametrize("task,speed", [("walk", 1.0), ("run", 5.0)])
def test_move_factor_under_at_over_speed(task, speed):
    env = h1.make(task)
    env.reset()
    for v in (-1.0, 0.0, 0.5 * speed, 0.99 * speed, speed, 2 * speed):
        terms = _set_state(env, qvel_lin=(v, 0.3, 0.0))
        np.testing.assert_allclose(env.com_velocity(), [v, 0.3, 0.0], atol=1e-12)
        tol = rewards.tolerance(v, bounds=(speed, float("inf")), margin=speed, value_at_margin=0, sigmoid="linear")
        assert terms["move"] == pytest.approx((5 * tol + 1) / 6, abs=1e-12)
        expect = 1.0 if v >= speed else (5 * max(0.0, 1 - (speed - v) / speed) + 1) / 6
        assert terms["move"] == pytest.approx(expect, abs=1e-9)
    assert _set_state(env, qvel_lin=(0.0, 0, 0))["move"] == pytest.approx(1 / 6)


@pytest.mark.parametrize("task", ["stand", "sit_simple"])
def test_dont_move_factor(task):
    env = h1.make(task)
    env.reset()
    for vx, vy in ((0, 0), (1.0, 0), (2.0, 0), (2.0, -2.0), (0.5, 3.0)):
        terms = _set_state(env, z=0.7, xy=(-0.25, 0) if task == "sit_simple" else (0, 0), qvel_lin=(vx, vy, 0.4))
        np.testing.assert_allclose(env.com_velocity(), [vx, vy, 0.4], atol=1e-12)
        ref = rewards.tolerance(np.array([vx, vy], float), margin=2).mean()
        assert terms["dont_move"] == pytest.approx(ref, abs=1e-12)
        expect = (_tol_gauss(abs(vx), 2) + _tol_gauss(abs(vy), 2)) / 2
        assert terms["dont_move"] == pytest.approx(expect, rel=1e-9)


def test_sit_geometry_factors():
    env = h1.make("sit_simple")
    env.reset()
    np.testing.assert_allclose(env.data.xpos[env._chair], [-0.25, 0, 0])
    # pelvis on the chair at sitting height, torso upright: every sit factor is 1
    terms = _set_state(env, z=0.70, xy=(-0.25, 0.0))
    assert terms["sitting"] == terms["on_chair"] == terms["seat"] == terms["upright"] == 1.0
    assert env.head_height() - env.data.site_xpos[env._imu, 2] == pytest.approx(0.7 - 0.27756)
    assert terms["posture"] == 1.0
    # off the chair by 0.1 beyond the x bound and 0.05 in y, too high by 0.18
    terms = _set_state(env, z=0.90, xy=(-0.25 + 0.29, 0.05))
    assert terms["sitting"] == pytest.approx(_tol_gauss(0.18, 0.2), rel=1e-9)
    assert terms["sitting"] == pytest.approx(rewards.tolerance(0.90, bounds=(0.68, 0.72), margin=0.2), abs=1e-12)
    assert terms["on_chair"] == pytest.approx(_tol_gauss(0.1, 0.2) * _tol_gauss(0.05, 0.1), rel=1e-9)
    assert terms["seat"] == pytest.approx(0.5 * terms["sitting"] + 0.5 * terms["on_chair"], abs=1e-15)
    # posture when leaning forward: head and imu heights from the rotation about y
    for tilt in (0.4, 0.8, 1.2):
        terms = _set_state(env, z=0.7, xy=(-0.25, 0), tilt=tilt)
        head = 0.7 * math.cos(tilt)
        imu = 0.04452 * math.sin(tilt) + 0.27756 * math.cos(tilt)
        ref = rewards.tolerance(head - imu, bounds=(0.35, 0.45), margin=0.3)
        assert terms["posture"] == pytest.approx(ref, abs=1e-9)
        if head - imu < 0.35:
            assert terms["posture"] == pytest.approx(_tol_gauss(0.35 - (head - imu), 0.3), rel=1e-7)
    assert _set_state(env, z=0.7, xy=(-0.25, 0), tilt=1.2)["posture"] < 0.5


def test_small_control_values():
    kw = dict(head_z=1.7, torso_zz=1.0, com_vel=np.zeros(3))
    assert h1.reward_terms("stand", actuator_force=np.zeros(19), **kw)["small_control"] == 1.0
    assert h1.reward_terms("stand", actuator_force=np.full(19, -10.0), **kw)["small_control"] == pytest.approx(0.8)
    assert h1.reward_terms("stand", actuator_force=np.full(19, 150.0), **kw)["small_control"] == pytest.approx(0.8)
    # quadratic: tol(5, margin 10) = 1 - 0.5**2 = 0.75
    assert h1.reward_terms("stand", actuator_force=np.full(19, 5.0), **kw)["small_control"] == pytest.approx(0.95)
    # through the env: a 5 N m ankle torque (action 5/40) and zero elsewhere
    env = h1.make("stand", seed=0)
    env.reset()
    a = np.zeros(19)
    a[h1.JOINT_NAMES.index("left_ankle")] = 5.0 / 40.0
    _, _, _, _, info = env.step(a)
    assert info["reward_terms"]["small_control"] == pytest.approx((4 + (18 + 0.75) / 19) / 5, abs=1e-12)
    ref = rewards.tolerance(env.data.actuator_force.copy(), margin=10, value_at_margin=0, sigmoid="quadratic")
    assert info["reward_terms"]["small_control"] == pytest.approx((4 + ref.mean()) / 5, abs=1e-15)


@pytest.mark.parametrize("task", TASKS)
def test_reward_is_product_of_factors_small_control_only_when_asked(task):
    rng = np.random.default_rng(0)
    for small in (False, True):
        env = h1.make(task, seed=0, small_control=small)
        assert ("small_control" in env.reward_factors) == small
        assert set(env.reward_factors) - {"small_control"} == set(h1.REWARD_FACTORS[task])
        env.reset()
        seen = []
        for t in range(25):
            a = rng.uniform(-1, 1, 19) * (t % 2)  # alternate random and zero torques
            _, r, terminated, _, info = env.step(a)
            terms = info["reward_terms"]
            prod = math.prod(terms[f] for f in env.reward_factors)
            assert r == pytest.approx(prod, rel=1e-12, abs=1e-300)
            full = math.prod(terms[f] for f in h1.REWARD_FACTORS[task]) * terms["small_control"]
            assert info["reward_hb"] == pytest.approx(full, rel=1e-12, abs=1e-300)
            assert 0.8 <= terms["small_control"] <= 1.0
            assert all(0.0 <= v <= 1.0 for v in terms.values())
            seen.append(terms["small_control"])
            if terminated:
                break
        assert min(seen) < 0.85 and max(seen) == 1.0  # random torques are large; zero torques cost nothing
    # the default reward leaves small_control out: it differs from HumanoidBench's when torques are applied
    env = h1.make(task, seed=0)
    env.reset()
    env.step(np.zeros(19))
    _, r, _, _, info = env.step(np.full(19, 0.6))  # every |torque| >= 10.8
    assert info["reward_terms"]["small_control"] == pytest.approx(0.8)
    assert r == pytest.approx(info["reward_hb"] / 0.8, rel=1e-12)


# ----------------------------------------------------------------------------- gymnasium API
@pytest.mark.parametrize("task", TASKS)
def test_check_env(task):
    env = h1.make(task, seed=0)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (51,) and env.action_space.shape == (19,)
    assert env.observation_space.dtype == np.float32
    genv = gym.make(f"pegrad/h1-{task}-v0")
    obs, _ = genv.reset(seed=0)
    assert obs.shape == (51,)
    genv.close()


def test_make_env_dispatch_and_errors():
    env = envs.make_env("h1-run", seed=0, small_control=True)
    assert isinstance(env.unwrapped, h1.H1Env) and env.unwrapped.small_control
    assert env.unwrapped.task == "run"
    with pytest.raises(EnvError, match="valid choices: .*h1-sit_simple"):
        envs.make_env("h1-sit")
    with pytest.raises(EnvError, match="valid choices: stand, walk, run, sit_simple"):
        h1.make("jump")
    with pytest.raises(EnvError, match="valid options: small_control"):
        envs.make_env("h1-walk", small_controls=True)
    with pytest.raises(EnvError, match="rgb_array"):
        h1.make("walk", render_mode="human")
    with pytest.raises(EnergyError):
        h1.make("walk", energy_weights=np.ones(12))
    with pytest.raises(EnvError, match="shape"):
        e = h1.make("walk")
        e.reset()
        e.step(np.zeros(12))


def test_seeding_reproducible():
    def rollout(seed, reset_seed=None):
        env = envs.make_env("h1-walk", seed=seed)
        obs = [env.reset(seed=reset_seed)[0]]
        rng = np.random.default_rng(7)
        for _ in range(10):
            obs.append(env.step(rng.uniform(-0.2, 0.2, 19))[0])
        obs.append(env.reset()[0])  # the second episode continues the seeded stream
        return np.stack(obs)

    a, b, c = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], c[0])
    np.testing.assert_array_equal(rollout(None, reset_seed=3), a)
    assert not np.array_equal(a[0], a[-1])
    # reset noise: U(+-0.01) around the keyframe, zero velocity; present on every coordinate
    env = h1.make("stand")
    first = []
    for s in range(20):
        obs, _ = env.reset(seed=s)
        dev = obs[:26] - KEYFRAME
        assert np.abs(dev[[0, 1, 2] + list(range(7, 26))]).max() <= 0.01 + 1e-6
        assert np.abs(dev[3:7]).max() <= 0.03 and abs(np.linalg.norm(obs[3:7]) - 1) < 1e-6
        assert np.all(obs[26:] == 0)
        first.append(dev)
    assert np.all(np.abs(np.stack(first)[:, 7:]).max(axis=0) > 0.002)


def test_observation_layout():
    env = h1.make("walk", seed=0)
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(8):
        obs, *_ = env.step(rng.uniform(-0.3, 0.3, 19))
    m, d = env.model, env.data
    pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
    assert h1.OBS_DIM == obs.size == 51
    np.testing.assert_allclose(obs[[h1.OBS_PELVIS_X, h1.OBS_PELVIS_Y, h1.OBS_PELVIS_Z]], d.xpos[pelvis], atol=1e-6)
    np.testing.assert_allclose(obs[h1.OBS_PELVIS_POS], d.xpos[pelvis], atol=1e-6)
    np.testing.assert_allclose(obs[h1.OBS_PELVIS_QUAT], d.xquat[pelvis], atol=1e-6)
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, pelvis, vel, 0)  # world frame, [ang, lin]
    np.testing.assert_allclose(obs[h1.OBS_PELVIS_LINVEL], vel[3:], atol=1e-5)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, pelvis, vel, 1)  # pelvis frame
    np.testing.assert_allclose(obs[h1.OBS_PELVIS_ANGVEL], vel[:3], atol=1e-5)
    for i, name in enumerate(h1.JOINT_NAMES):
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert obs[h1.OBS_JOINT_POS][i] == np.float32(d.qpos[m.jnt_qposadr[j]])
        assert obs[h1.OBS_JOINT_VEL][i] == np.float32(d.qvel[m.jnt_dofadr[j]])
    assert np.abs(obs[h1.OBS_JOINT_VEL]).max() > 0  # the robot moved


def test_render_rgb_array():
    env = h1.make("sit_simple", render_mode="rgb_array", render_size=(48, 64))
    env.reset()
    try:
        img = env.render()
    except Exception as e:  # no OpenGL on this machine
        pytest.skip(f"no rendering backend: {e}")
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 0
    env.close()
