"""Tests of the Go2 model, the go2-saw task, the batched simulator and the AMP demonstrations."""

from __future__ import annotations

import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

import envs
from envs import go2
from envs.energy import EnergyMeter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))


def _env(**kw):
    kw.setdefault("domain_randomization", False)
    kw.setdefault("obs_noise", False)
    return go2.make("saw", **kw)


# ------------------------------------------------------------------ model
def test_model_sizes_and_mass():
    m = go2.load_model(pd=False)
    assert (m.nq, m.nv, m.nu) == (19, 18, 12)
    assert abs(float(m.body_mass.sum()) - 15.2064) < 0.01
    assert m.opt.timestep == pytest.approx(go2.SIM_DT)
    assert m.nmesh == 0
    # motors with Unitree's torque limits, and the home keyframe
    assert np.all(m.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED) and np.all(m.actuator_biastype == 0)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], go2.to_actuator_order(go2.TORQUE_LIMITS))
    key = m.key("home")
    np.testing.assert_allclose(key.qpos[7:], [0, 0.9, -1.8] * 4)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "imu") >= 0
    foot = m.geom("FL")
    assert foot.size[0] == pytest.approx(0.022) and foot.condim[0] == 6 and foot.priority[0] == 1


def test_order_mapping_round_trip_and_matches_model():
    x = np.arange(12.0)
    np.testing.assert_array_equal(go2.to_qpos_order(go2.to_actuator_order(x)), x)
    np.testing.assert_array_equal(go2.to_actuator_order(go2.to_qpos_order(x)), x)
    assert sorted(go2.QPOS_TO_ACT.tolist()) == list(range(12)) and not np.array_equal(go2.QPOS_TO_ACT, np.arange(12))
    m = go2.load_model()
    lay = go2.sensor_layout(m)
    # joints in qpos order occupy consecutive qpos slots 7..18 in the model
    np.testing.assert_array_equal(lay.qpos_adr, np.arange(7, 19))
    for a in range(12):
        j = m.actuator_trnid[a, 0]
        assert m.joint(j).name == go2.JOINT_NAMES[go2.QPOS_TO_ACT[a]]
        assert m.actuator(a).name == go2.ACTUATOR_NAMES[a]
    assert go2.ACTUATOR_NAMES[:3] == ("FR_hip", "FR_thigh", "FR_calf")
    assert go2.JOINT_NAMES[:3] == ("FL_hip_joint", "FL_thigh_joint", "FL_calf_joint")


def test_pd_torque_formula_and_clipping():
    m = go2.load_model()
    d = mujoco.MjData(m)
    lay = go2.sensor_layout(m)
    rng = np.random.default_rng(0)
    d.qpos[2], d.qpos[3] = 0.4, 1.0
    d.qpos[lay.qpos_adr] = go2.DEFAULT_DOF_POS + rng.uniform(-0.2, 0.2, 12)
    d.qvel[lay.dof_adr] = rng.uniform(-5, 5, 12)
    target = go2.DEFAULT_DOF_POS + go2.ACTION_SCALE * np.array([0.3, -8, 9, 0.1, 0.2, -0.4, 10, 10, -10, 0, 0, 0.5])
    d.ctrl[:] = go2.to_actuator_order(target)
    mujoco.mj_forward(m, d)
    q, qd = d.qpos[lay.qpos_adr], d.qvel[lay.dof_adr]
    raw = go2.KP * (target - q) - go2.KD * qd
    expected = go2.pd_torque(target, q, qd)
    np.testing.assert_allclose(go2.to_qpos_order(d.actuator_force), expected, rtol=1e-12, atol=1e-12)
    clipped = np.abs(raw) > go2.TORQUE_LIMITS
    assert clipped.any() and (~clipped).any()
    np.testing.assert_array_equal(np.abs(expected[clipped]), go2.TORQUE_LIMITS[clipped])
    np.testing.assert_allclose(expected[~clipped], raw[~clipped], rtol=1e-12)


def test_energy_is_meter_of_applied_pd_torques():
    """The single env's energy is EnergyMeter fed the per-substep PD torques of the formula."""
    env = _env(seed=3, energy="mech_power")
    env.reset()
    sim = env.sim
    a = np.full(12, 0.5)
    target = go2.DEFAULT_DOF_POS + go2.ACTION_SCALE * a
    # replay the substeps by hand on a copy and feed a fresh meter from the formula
    m, d = sim.model(0), sim.datas[0]
    d2 = mujoco.MjData(m)
    mujoco.mj_setState(m, d2, sim.state[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d2.ctrl[:] = go2.to_actuator_order(target)
    meter = EnergyMeter(12, "mech_power")
    lay = sim.layout
    for _ in range(go2.DECIMATION):
        tau = go2.pd_torque(target, d2.qpos[lay.qpos_adr], d2.qvel[lay.dof_adr])
        vel = d2.qvel[lay.dof_adr].copy()
        mujoco.mj_step(m, d2)
        meter.add(go2.to_actuator_order(tau), go2.to_actuator_order(vel))
    ref = meter.read()
    _, _, _, _, info = env.step(a)
    for k in ("energy", "energy_abs_torque", "energy_abs_actuator_force", "energy_mech_power"):
        assert info[k] == pytest.approx(ref[k], rel=1e-9)
    assert info["energy"] == info["energy_mech_power"] != info["energy_abs_torque"]
    assert np.all(m.actuator_gear[:, 0] == 1.0)  # Go2: gear 1, torque == actuator force
    assert info["energy_abs_torque"] == info["energy_abs_actuator_force"]


# ------------------------------------------------------------------ task
def stand_zero_action(env, seconds=5.0):
    """Zero action from reset for ``seconds``: base heights per step and the last info (never ends)."""
    env.reset()
    heights = []
    for _ in range(int(seconds / go2.DT)):
        _, _, term, trunc, info = env.step(np.zeros(12))
        assert not term and not trunc
        heights.append(env.sim.qpos[0, 2])
    return np.array(heights), info


def test_standing_5s_zero_action():
    env = _env(seed=0, fixed_command=(0.0, 0.0, 0.0))
    heights, info = stand_zero_action(env)
    assert 0.20 < heights[50:].min() and heights[50:].max() < 0.36
    assert np.ptp(heights[-50:]) < 0.005  # settled
    roll, pitch = go2.roll_pitch(env.sim.qpos[:, 3:7])
    assert abs(roll[0]) < 0.05 and abs(pitch[0]) < 0.05
    assert info["reward_terms"]["feet_air_time"] == 0.0  # zero command: no air-time reward


def test_fall_triggers_termination():
    # legs thrown outwards and up: the robot collapses onto its base
    env = _env(seed=0, fixed_command=(0.0, 0.0, 0.0))
    env.reset()
    a = (np.array([0.8, -1.5, -0.9, -0.8, -1.5, -0.9, 0.8, -0.5, -0.9, -0.8, -0.5, -0.9]) - go2.DEFAULT_DOF_POS) / 0.25
    for t in range(200):
        _, _, term, trunc, info = env.step(a)
        if term:
            break
    assert term and not trunc and t < 150
    # each condition alone terminates: tilt past the roll limit, low base height
    task = env.unwrapped._task
    for roll, z in ((0.9, 0.4), (0.0, 0.12)):
        env.reset()
        qpos = task.sim.qpos[0].copy()
        qpos[2] = z
        qpos[3:7] = [np.cos(roll / 2), np.sin(roll / 2), 0, 0]
        task.sim.set_state(0, qpos, np.zeros(18))
        _, _, term, _, _ = env.step(np.zeros(12))
        assert term
    # base contact is detected: the base box on the floor, upright, legs folded up
    env.reset()
    qpos = task.sim.qpos[0].copy()
    qpos[2], qpos[3:7] = 0.056, [1, 0, 0, 0]
    qpos[7:] = np.tile([0.0, 2.5, -2.7], 4)
    task.sim.set_state(0, qpos, np.zeros(18))
    _, _, term, _, info = env.step((np.tile([0.0, 2.5, -2.7], 4) - go2.DEFAULT_DOF_POS) / 0.25)
    assert info["base_contact"] and term


def test_no_termination_when_upright_at_height():
    env = _env(seed=0)
    env.reset()
    _, _, term, trunc, info = env.step(np.zeros(12))
    assert not term and not trunc and not info["base_contact"]


def test_observation_layout_and_scales():
    env = _env(seed=0)
    env.reset()
    task = env.unwrapped._task
    rng = np.random.default_rng(1)
    yaw = 0.7
    qpos = np.zeros(19)
    qpos[:3] = [0.3, -0.2, 0.33]
    qpos[3:7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]   # yawed: base-frame velocity differs from world
    q = go2.DEFAULT_DOF_POS + rng.uniform(-0.3, 0.3, 12)
    qpos[7:] = q
    qvel = rng.uniform(-1, 1, 18)
    task.sim.set_state(0, qpos, qvel)
    task.commands[0] = [0.4, -0.3, 0.8]
    task.last_actions[0] = rng.uniform(-1, 1, 12)
    obs = task.observe()[0]
    assert obs.shape == (48,)
    s = go2.OBS_SLICES
    c, sn = np.cos(yaw), np.sin(yaw)
    v_b = np.array([c * qvel[0] + sn * qvel[1], -sn * qvel[0] + c * qvel[1], qvel[2]])
    np.testing.assert_allclose(obs[s["lin_vel"]], 2.0 * v_b, atol=1e-12)
    np.testing.assert_allclose(obs[s["ang_vel"]], 0.25 * qvel[3:6], atol=1e-12)
    # ... and both equal MuJoCo's own base-frame velocity of the base body
    d = task.sim.datas[0]
    vel6 = np.zeros(6)
    mujoco.mj_objectVelocity(task.sim.model(0), d, mujoco.mjtObj.mjOBJ_XBODY, 1, vel6, 1)
    np.testing.assert_allclose(obs[s["lin_vel"]], 2.0 * vel6[3:], atol=1e-9)
    np.testing.assert_allclose(obs[s["ang_vel"]], 0.25 * vel6[:3], atol=1e-9)
    np.testing.assert_allclose(obs[s["gravity"]], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(obs[s["commands"]], [0.8, -0.6, 0.2], atol=1e-12)
    np.testing.assert_allclose(obs[s["dof_pos"]], q - go2.DEFAULT_DOF_POS, atol=1e-12)
    np.testing.assert_allclose(obs[s["dof_vel"]], 0.05 * qvel[6:], atol=1e-12)
    np.testing.assert_allclose(obs[s["actions"]], task.last_actions[0], atol=1e-12)
    # pitched base: projected gravity gets an x component
    qpos[3:7] = [np.cos(0.2), 0, np.sin(0.2), 0]
    task.sim.set_state(0, qpos, qvel)
    g = task.observe()[0][s["gravity"]]
    np.testing.assert_allclose(g, [np.sin(0.4), 0, -np.cos(0.4)], atol=1e-12)
    # noise: uniform within the listed bounds (scaled), zero on commands and actions
    task.obs_noise = True
    noisy = np.stack([task.observe()[0] for _ in range(300)])
    task.obs_noise = False
    dev = noisy - task.observe()[0]
    bounds = np.concatenate([np.full(3, 0.2), np.full(3, 0.05), np.full(3, 0.05), np.zeros(3),
                             np.full(12, 0.01), np.full(12, 0.075), np.zeros(12)])
    assert np.all(np.abs(dev) <= bounds + 1e-12)
    assert np.all(np.abs(dev).max(axis=0)[bounds > 0] > 0.8 * bounds[bounds > 0])


def test_last_action_is_clipped_action():
    env = _env(seed=0)
    env.reset()
    a = np.zeros(12)
    a[0], a[1] = 50.0, -0.5
    obs, *_ = env.step(a)
    np.testing.assert_allclose(obs[36:48], np.clip(a, -go2.ACTION_CLIP, go2.ACTION_CLIP), atol=1e-6)


def test_command_sampling_zero_share_and_ranges():
    task = go2._SaWTask(1, 0, "abs_torque", None, None, False, False, "loop", None)
    cmds = np.array([task._sample_command(0) for _ in range(5000)])
    zero = np.all(cmds == 0.0, axis=1)
    assert abs(zero.mean() - go2.ZERO_COMMAND_PROB) < 0.03
    nz = cmds[~zero]
    assert np.all(np.abs(nz) <= 1.0)
    speed = np.hypot(nz[:, 0], nz[:, 1])
    assert np.all((speed == 0) | (speed >= go2.SMALL_COMMAND))
    assert (speed == 0).any() and np.all(nz[speed == 0][:, 2] != 0)  # small xy zeroed, yaw kept
    assert nz[:, 0].min() < -0.9 and nz[:, 0].max() > 0.9


def test_command_resampled_during_episode_and_fixed_command():
    env = _env(seed=4)
    env.reset()
    cmds = []
    for _ in range(go2.COMMAND_RESAMPLE_STEPS + 2):
        _, _, term, trunc, info = env.step(np.zeros(12))
        assert not (term or trunc)
        cmds.append(info["command"])
    cmds = np.array(cmds)
    k = go2.COMMAND_RESAMPLE_STEPS
    assert np.all(cmds[: k - 1] == cmds[0])          # held for 10 s
    assert not np.array_equal(cmds[k - 1], cmds[k - 2])  # resampled at step 500 (10 s)
    fixed = _env(seed=4, fixed_command=(0.5, 0.0, 0.0))
    fixed.reset()
    for _ in range(3):
        fixed.reset()
        assert np.array_equal(fixed.command, [0.5, 0, 0])
    with pytest.raises(envs.EnvError):
        go2.make("saw", fixed_command=(0.5, 0.0))


def test_check_env_and_make_env():
    from gymnasium.utils.env_checker import check_env
    check_env(go2.make("saw", seed=0), skip_render_check=True)
    env = envs.make_env("go2-saw", seed=0, fixed_command=(0.5, 0, 0))
    obs, _ = env.reset()
    assert obs.shape == (48,) and obs.dtype == np.float32
    assert env.action_space.shape == (12,)
    import gymnasium as gym
    genv = gym.make("pegrad/go2-saw-v0", seed=1)
    assert genv.reset(seed=1)[0].shape == (48,)
    with pytest.raises(envs.EnvError):
        envs.make_env("go2-run")
    with pytest.raises(envs.EnvError, match="valid choices"):
        go2.Go2VecEnv(2, backend="gpu")
    with pytest.raises(envs.EnvError, match="unknown backend 'gpu'; valid choices: rollout, loop, warp$"):
        go2.make_vec_env(2, backend="gpu")
    with pytest.raises(envs.EnvError, match=r"make_vec_env\(backend='warp'"):  # the C class is not a dispatcher
        go2.Go2VecEnv(2, 0, "abs_torque", None, True, True, None, "warp")
    for backend in ("rollout", "loop"):
        v = go2.make_vec_env(2, seed=0, backend=backend, num_threads=1)
        assert type(v) is go2.Go2VecEnv and v.backend == backend and v.num_envs == 2
        v.close()
    assert envs.make_vec_env is go2.make_vec_env
    with pytest.raises(ValueError, match="valid choices"):
        go2.make("saw", energy="joules")


def test_seeding_reproducible():
    def run(seed):
        env = go2.make("saw", seed=seed)  # domain randomisation and noise on
        obs = [env.reset()[0]]
        rng = np.random.default_rng(0)
        for _ in range(30):
            obs.append(env.step(rng.uniform(-1, 1, 12))[0])
        return np.array(obs), env.sim.model(0).body_mass.copy()
    a, ma = run(7)
    b, mb = run(7)
    c, mc = run(8)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ma, mb)
    assert not np.allclose(a, c) and not np.allclose(ma, mc)


def test_domain_randomisation_ranges():
    venv = go2.Go2VecEnv(num_envs=6, seed=0)
    venv.reset()
    base = go2.load_model()
    sim = venv._task.sim
    for i in range(6):
        m = sim.model(i)
        f = m.geom_friction[:, 0]
        assert np.all(f == f[0]) and 0.5 <= f[0] <= 1.25
        ratio = m.body_mass[2:] / base.body_mass[2:]
        assert np.all((ratio >= 0.9) & (ratio <= 1.1)) and np.ptp(ratio) > 0
        assert abs(m.body_mass[1] - base.body_mass[1]) <= 1.0
    assert len({float(sim.model(i).geom_friction[0, 0]) for i in range(6)}) == 6
    off = go2.Go2VecEnv(num_envs=2, seed=0, domain_randomization=False)
    off.reset()
    np.testing.assert_array_equal(off._task.sim.model(1).body_mass, base.body_mass)


def test_push_sets_base_velocity():
    venv = go2.Go2VecEnv(num_envs=1, seed=0, fixed_command=(0, 0, 0), obs_noise=False)
    venv.reset()
    task = venv._task
    task.episode_step[:] = go2.PUSH_STEPS - 1
    task.commands[:] = 0
    venv.step(np.zeros((1, 12)))
    v = venv.base_lin_vel()[0]
    assert np.all(np.abs(v[:2]) <= go2.PUSH_VEL) and np.abs(v[:2]).max() > 0.1


def test_batched_equals_single_envs():
    n, seed, steps = 3, 11, 120
    venv = go2.Go2VecEnv(num_envs=n, seed=seed, backend="rollout", num_threads=2)
    singles = [go2.make("saw", seed=seed + i) for i in range(n)]
    obs_v, _ = venv.reset()
    obs_s = np.stack([e.reset()[0] for e in singles])
    np.testing.assert_array_equal(obs_v, obs_s)
    rng = np.random.default_rng(0)
    resets = 0
    for t in range(steps):
        a = rng.normal(0, 1.0, (n, 12)) * (3.0 if t > 40 else 0.3)  # later: violent, so episodes end
        obs_v, r_v, te_v, tr_v, info_v = venv.step(a)
        for i, e in enumerate(singles):
            o, r, te, tr, info = e.step(a[i])
            assert r == r_v[i] and te == te_v[i] and tr == tr_v[i]
            assert info["energy"] == pytest.approx(info_v["energy"][i], rel=1e-12, abs=1e-12)
            assert info["energy_mech_power"] == pytest.approx(info_v["energy_mech_power"][i], rel=1e-12, abs=1e-12)
            for k, v in info["reward_terms"].items():
                assert v == info_v["reward_terms"][k][i]
            np.testing.assert_array_equal(info["amp_obs"], info_v["amp_obs"][i])
            if te or tr:
                resets += 1
                np.testing.assert_array_equal(o, info_v["final_obs"][i])
                assert info_v["_episode"][i] and info_v["episode"]["l"][i] == e.unwrapped._task.episode_step[0]
                o, _ = e.reset()
            np.testing.assert_array_equal(o, obs_v[i])
        np.testing.assert_array_equal(venv.amp_obs(), np.stack([e.unwrapped._task.amp_obs()[0] for e in singles]))
    assert resets >= 1
    venv.close()


def test_rollout_and_loop_backends_identical():
    out = []
    for backend in ("rollout", "loop"):
        venv = go2.Go2VecEnv(num_envs=4, seed=2, backend=backend)
        obs = [venv.reset()[0]]
        rng = np.random.default_rng(5)
        e = []
        for _ in range(40):
            o, r, te, tr, info = venv.step(rng.normal(0, 2.0, (4, 12)))
            obs.append(o)
            e.append(info["energy"])
        out.append((np.array(obs), np.array(e), venv.base_pos()))
        venv.close()
    for x, y in zip(*out):
        np.testing.assert_array_equal(x, y)


def test_vec_env_contract():
    venv = go2.Go2VecEnv(num_envs=2, seed=0, fixed_command=(0.5, 0.0, 0.0))
    obs, _ = venv.reset()
    assert obs.shape == (2, 48) and obs.dtype == np.float32
    assert (venv.num_envs, venv.obs_dim, venv.act_dim) == (2, 48, 12) and venv.dt == pytest.approx(0.02)
    assert venv.kp == 20 and venv.kd == 0.5 and venv.action_scale == 0.25
    assert venv.default_dof_pos.shape == (12,) and venv.torque_limits.shape == (12,)
    assert set(venv.obs_scales) >= {"lin_vel", "ang_vel", "commands", "dof_pos", "dof_vel"}
    obs, rew, te, tr, info = venv.step(np.zeros((2, 12), np.float32))
    assert rew.shape == (2,) and te.dtype == bool and tr.dtype == bool
    names = {"lin_vel_xy", "ang_vel_yaw", "feet_air_time", "lin_vel_z", "ang_vel_xy", "orientation", "torque"}
    assert set(info["reward_terms"]) == names
    total = sum(v for k, v in info["reward_terms"].items() if k != "torque")
    np.testing.assert_allclose(rew, total)
    assert np.all(info["reward_terms"]["torque"] < 0)
    for k in ("energy", "energy_abs_torque", "energy_mech_power"):
        assert info[k].shape == (2,) and np.all(info[k] > 0)
    assert info["amp_obs"].shape == (2, 24) and info["final_obs"].shape == (2, 48)
    assert set(info["episode"]) >= {"r", "l", "e"} and info["_episode"].dtype == bool
    assert venv.base_pos().shape == (2, 3) and venv.base_lin_vel().shape == (2, 3)
    assert venv.feet_contact().shape == (2, 4) and venv.feet_contact().dtype == bool
    assert not venv.feet_contact().all()  # one step after the reset the robots are still dropping
    for _ in range(20):
        venv.step(np.zeros((2, 12), np.float32))
    assert venv.feet_contact().all()  # settled: all four feet on the floor
    np.testing.assert_array_equal(obs[:, 9:12], [[1.0, 0.0, 0.0]] * 2)
    venv.set_command([0.0, 0.0, 0.0])
    obs, *_ = venv.step(np.zeros((2, 12)))
    np.testing.assert_array_equal(obs[:, 9:12], 0.0)
    venv.set_command(np.array([[0.2, 0.0, 0.0], [0.0, 0.3, 0.5]]))
    np.testing.assert_array_equal(venv.commands, [[0.2, 0, 0], [0, 0.3, 0.5]])
    venv.close()


def test_reward_terms_values():
    """Weighted terms equal the FACTS formulas times weight and dt on a known state."""
    venv = go2.Go2VecEnv(num_envs=1, seed=0, fixed_command=(0.5, 0.2, -0.3), domain_randomization=False,
                         obs_noise=False)
    venv.reset()
    _, _, _, _, info = venv.step(np.zeros((1, 12)))
    sim = venv._task.sim
    rot = go2.quat_to_mat(sim.qpos[:, 3:7])[0]
    v = rot.T @ sim.qvel[0, :3]
    w = sim.qvel[0, 3:6]
    roll, pitch = go2.roll_pitch(sim.qpos[:, 3:7])
    dt = go2.DT
    t = {k: float(x[0]) for k, x in info["reward_terms"].items()}
    assert t["lin_vel_xy"] == pytest.approx(1.5 * dt * np.exp(-((0.5 - v[0]) ** 2 + (0.2 - v[1]) ** 2) / 0.25))
    assert t["ang_vel_yaw"] == pytest.approx(0.75 * dt * np.exp(-((-0.3 - w[2]) ** 2) / 0.25))
    assert t["lin_vel_z"] == pytest.approx(-2.0 * dt * v[2] ** 2)
    assert t["ang_vel_xy"] == pytest.approx(-0.05 * dt * (w[0] ** 2 + w[1] ** 2))
    assert t["orientation"] == pytest.approx(-2.5 * dt * (roll[0] ** 2 + pitch[0] ** 2))
    frc = venv._task.sim._sens[0, :, venv._task.lay.s_frc]
    assert t["torque"] == pytest.approx(-0.0002 * dt * (frc ** 2).sum(axis=1).mean())
    assert t["torque"] == pytest.approx(-0.0002 * dt * info["torque_sq"][0])
    venv.close()


# ------------------------------------------------------------------ demonstrations
def test_leg_ik_inverts_fk_and_matches_model():
    import make_go2_demos as gen
    rng = np.random.default_rng(0)
    m = go2.load_model()
    d = mujoco.MjData(m)
    lay = go2.sensor_layout(m)
    q = go2.DEFAULT_DOF_POS + rng.uniform(-0.4, 0.4, 12)
    d.qpos[3] = 1.0
    d.qpos[lay.qpos_adr] = q
    mujoco.mj_kinematics(m, d)
    for k, leg in enumerate(go2.LEGS_QPOS):
        qk = q[3 * k:3 * k + 3]
        p = gen.leg_fk(qk, gen.SIDE[k])
        np.testing.assert_allclose(gen.leg_ik(p, gen.SIDE[k]), qk, atol=1e-9)
        # FK against MuJoCo: the foot sphere centre relative to the hip body (its 2 mm x offset aside)
        site = d.site(leg + "_foot").xpos - d.body(leg + "_hip").xpos
        np.testing.assert_allclose(p, site, atol=3e-3)


def test_demo_data_shape_rate_limits():
    demos = go2.load_demos()
    assert demos.frames.ndim == 2 and demos.frames.shape[1] == 24 and demos.frames.dtype == np.float32
    assert len(demos) >= 50 * 20  # at least 20 s
    assert demos.rate == 50 and demos.meta["rate"] == 50
    assert tuple(demos.joint_order) == go2.JOINT_NAMES
    assert "trot" in demos.meta["how"]
    names = [c["name"] for c in demos.meta["clips"]]
    assert "stand" in names and "walk_0.50" in names
    m = go2.load_model()
    lay = go2.sensor_layout(m)
    lo = m.jnt_range[[m.joint(j).id for j in go2.JOINT_NAMES], 0]
    hi = m.jnt_range[[m.joint(j).id for j in go2.JOINT_NAMES], 1]
    q = demos.frames[:, :12]
    assert np.all(q >= lo - 1e-3) and np.all(q <= hi + 1e-3)
    assert np.all(np.isfinite(demos.frames)) and np.abs(demos.frames[:, 12:]).max() < 30
    # frames are 50 Hz samples: velocities integrate to the positions (trapezoid, within 2 cm rad)
    a, b = demos.segments[names.index("walk_0.50")]
    f = demos.frames[a:b]
    dq = f[1:, :12] - f[:-1, :12]
    pred = 0.5 * (f[1:, 12:] + f[:-1, 12:]) / demos.rate
    assert np.abs(dq - pred).mean() < 0.02 and np.abs(dq).mean() > 0.01
    s, s1 = demos.sample_pairs(256, np.random.default_rng(0))
    assert s.shape == s1.shape == (256, 24)
    idx = [int(np.flatnonzero((demos.frames == x).all(axis=1))[0]) for x in s[:20]]
    for i, x1 in zip(idx, s1[:20]):
        np.testing.assert_array_equal(demos.frames[i + 1], x1)
        assert not any(i + 1 == bnd for _, bnd in demos.segments)
    assert demos.windows(10).shape[1:] == (10, 24)


def test_demo_replay_walks_at_commanded_speed():
    import make_go2_demos as gen
    frames, vel, fell, terms, feet_z = gen.replay((0.5, 0.0, 0.0), seconds=4.0, seed=1)
    assert not fell and len(frames) == 200
    settled = int(gen.RAMP / go2.DT) + 25
    vx = vel[settled:, 0].mean()
    assert 0.4 < vx < 0.6
    assert abs(vel[settled:, 1].mean()) < 0.1 and abs(vel[settled:, 2].mean()) < 0.1
    assert terms["feet_air_time"] != 0.0  # the feet leave the ground (trot)
    # swing clearance about 0.08 m; diagonal pairs in antiphase: FL with RR, FR with RL
    lift = feet_z[settled:]
    assert np.all((0.06 < lift.max(axis=0)) & (lift.max(axis=0) < 0.11))
    up = lift > 0.02
    assert (up[:, 0] == up[:, 3]).mean() > 0.8 and (up[:, 1] == up[:, 2]).mean() > 0.8
    assert (up[:, 0] & up[:, 1]).mean() < 0.05
    frames, vel, fell, _, feet_z = gen.replay((0.0, 0.0, 0.0), seconds=2.0, seed=1)
    assert not fell and np.abs(vel[25:]).max() < 0.05 and feet_z[25:].max() < 0.005  # settled, feet down


def test_vec_env_state_round_trip_continues_exactly():
    rng = np.random.default_rng(3)
    acts = rng.normal(0, 0.5, (60, 2, 12))
    a = go2.Go2VecEnv(num_envs=2, seed=4)
    a.reset()
    for x in acts[:30]:
        a.step(x)
    st = a.get_state()
    b = go2.Go2VecEnv(num_envs=2, seed=99)
    b.reset()
    b.set_state(st)
    for x in acts[30:]:
        oa, ra, ta, tra, ia = a.step(x)
        ob, rb, tb, trb, ib = b.step(x)
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(ia["energy"], ib["energy"])
    with pytest.raises(ValueError, match="saved state holds 2 envs"):
        go2.Go2VecEnv(num_envs=3, seed=0).set_state(st)


# ------------------------------------------------------------------ GPU-friendly model variant (C backends)
def test_gpu_model_variant_stands_and_replays_the_demos():
    """GPU_MODEL_OPTIONS (feet + base contacts, 10/20 solver iterations) keeps the checked behaviour."""
    import make_go2_demos as gen
    opts = go2.GPU_MODEL_OPTIONS
    m = go2.load_model(**opts)
    colliding = [m.geom(g).name for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    assert sorted(colliding) == sorted(("floor",) + go2.FOOT_NAMES + go2.BASE_GEOMS)
    assert (m.opt.iterations, m.opt.ls_iterations) == (10, 20)
    heights, _ = stand_zero_action(_env(seed=0, fixed_command=(0.0, 0.0, 0.0), model_options=opts))
    assert 0.20 < heights[50:].min() and heights[50:].max() < 0.36 and np.ptp(heights[-50:]) < 0.005
    walk = _env(seed=1, fixed_command=(0.5, 0.0, 0.0), model_options=opts)
    frames, vel, fell, _, _ = gen.replay((0.5, 0.0, 0.0), seconds=4.0, seed=1, env=walk)
    settled = int(gen.RAMP / go2.DT) + 25
    assert not fell and len(frames) == 200 and 0.4 < vel[settled:, 0].mean() < 0.6


# ------------------------------------------------------------------ MuJoCo Warp backend (Warp's cpu device)
@pytest.fixture(scope="module")
def warp_backend():
    """envs.go2_warp with its kernels compiled (once per process; Warp's kernel cache keeps them
    between processes). Skips, with one line saying why, where Warp cannot compile them."""
    try:
        import torch
        from envs import go2_warp
        v = go2.make_vec_env(num_envs=1, seed=0, backend="warp", device="cpu")  # DR + noise: every kernel
        v.reset()
        v.step(torch.zeros(1, 12))
    except Exception as e:  # noqa: BLE001 (any failure to import, build or compile means: no Warp here)
        pytest.skip(f"MuJoCo Warp cannot run on this machine: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    return go2_warp


class _ReplayCStreams:
    """A Warp-backend sampler that draws from the C backend's per-env numpy streams (env i:
    seed + i) in the C backend's order, so both backends see the same initial states, commands,
    pushes, noise and randomised model parameters. Python loops: test use only."""

    def __init__(self, seed, n, nbody, device="cpu"):
        self.rngs = [np.random.default_rng(seed + i) for i in range(n)]
        self.n, self.nbody, self.device = n, nbody, device

    def _cmd(self, r):  # the C backend's _sample_command
        if r.random() < go2.ZERO_COMMAND_PROB:
            return np.zeros(3)
        c = np.array([r.uniform(*go2.COMMAND_RANGES[k]) for k in ("vx", "vy", "wz")])
        if np.hypot(c[0], c[1]) < go2.SMALL_COMMAND:
            c[:2] = 0.0
        return c

    def _each(self, mask, width, draw):
        import torch
        out = np.zeros((self.n, width))
        for i in np.flatnonzero(mask.cpu().numpy()):
            out[i] = draw(self.rngs[i])
        return torch.as_tensor(out, dtype=torch.float32, device=self.device)

    def command(self, mask):
        return self._each(mask, 3, self._cmd)

    def push(self, mask):
        return self._each(mask, 2, lambda r: r.uniform(-go2.PUSH_VEL, go2.PUSH_VEL, 2))

    def obs_noise(self, mask):
        return self._each(mask, go2.OBS_DIM, lambda r: r.uniform(-1.0, 1.0, go2.OBS_DIM))

    def reset(self, mask, randomize, command):
        import torch
        nb = self.nbody
        def draw(r):  # the C backend's reset_env order: randomise, initial state, command
            x = [r.uniform(*go2.FRICTION_RANGE), *r.uniform(*go2.LINK_MASS_SCALE, size=nb),
                 r.uniform(*go2.BASE_MASS_ADD)] if randomize else [0.0] * (nb + 2)
            x += [*r.uniform(-go2.INIT_JOINT_NOISE, go2.INIT_JOINT_NOISE, 12),
                  *r.uniform(-go2.INIT_VEL_NOISE, go2.INIT_VEL_NOISE, 6)]
            return x + list(self._cmd(r) if command else np.zeros(3))
        x = self._each(mask, nb + 23, draw)
        return {"friction": x[:, 0], "mass_scale": x[:, 1:nb + 1], "base_mass_add": x[:, nb + 1],
                "joint": x[:, nb + 2:nb + 14], "vel": x[:, nb + 14:nb + 20], "command": x[:, nb + 20:]}


def _warp_devices():
    """Warp's cpu device always; CUDA too where Warp and torch both see a GPU (not on CI)."""
    try:
        import torch
        import warp
        return ["cpu"] + (["cuda"] if warp.is_cuda_available() and torch.cuda.is_available() else [])
    except Exception:  # noqa: BLE001 (no Warp: the fixture skips with the reason)
        return ["cpu"]


@pytest.mark.parametrize("device", _warp_devices())
def test_warp_matches_rollout_backend(warp_backend, device):
    """N = 4, 50 policy steps with domain randomisation, observation noise, a truncation reset, a
    push, a command resample and an explicitly set model parameter, from the same draws.

    Tolerances (float32): MuJoCo Warp integrates in float32 (eps 6e-8) with solver tolerance 1e-6,
    the C backend in float64 with 1e-8; over 200 substeps of contact dynamics the state differs by
    ~1e-5 (qpos 1.2e-5 observed). Bounds are 5-10x the maxima observed here: observations 1e-4
    (observed 1.2e-5; O(1) entries), reward and each reward term 5e-6 (5.9e-7; terms are O(0.03)
    after x dt), sum|tau| and sum tau^2 1e-4 relative (2.0e-5), sum|tau qd| 3e-4 relative (6.1e-5:
    it also carries qd's error), AMP frames 2e-3 (2.3e-4; joint velocities up to ~20 rad/s); the
    discrete outcomes (terminated, truncated, _episode, episode length) exactly."""
    import torch
    n, seed = 4, 3
    c = go2.Go2VecEnv(num_envs=n, seed=seed, backend="rollout", num_threads=1, model_options=go2.GPU_MODEL_OPTIONS)
    w = go2.make_vec_env(num_envs=n, seed=seed, backend="warp", device=device)
    assert isinstance(w, warp_backend.Go2WarpVecEnv) and isinstance(w, go2.Go2VecEnvBase)
    assert isinstance(c, go2.Go2VecEnv) and isinstance(c, go2.Go2VecEnvBase)
    contract = ("num_envs", "energy", "metadata", "single_observation_space", "single_action_space", "observation_space",
                "action_space", "obs_dim", "act_dim", "amp_obs_dim", "dt", "sim_dt", "decimation", "kp", "kd",
                "action_scale", "action_clip", "obs_scales", "reward_weights", "reward_dt_scale",
                "max_episode_steps", "joint_names")
    for name in contract:  # set once, by the base class, for both backends
        assert getattr(w, name) == getattr(c, name), name
    assert np.array_equal(w.default_dof_pos, c.default_dof_pos) and np.array_equal(w.torque_limits, c.torque_limits)
    assert (w.backend, c.backend) == ("warp", "rollout")
    assert w.sim.model_options == go2.GPU_MODEL_OPTIONS and w.device.type == device
    w.sampler = _ReplayCStreams(seed, n, w.nbody, w.device)
    (oc, _), (ow, info0) = c.reset(), w.reset()
    assert torch.is_tensor(ow) and ow.dtype == torch.float32 and ow.device.type == device

    def np_(x):
        return x.detach().cpu().numpy()
    np.testing.assert_allclose(np_(info0["command"]), c.commands, atol=1e-6)
    np.testing.assert_allclose(np_(ow), oc, atol=1e-6)
    sim = c._task.sim
    np.testing.assert_allclose(np_(w.sim.body_mass), [sim.model(i).body_mass for i in range(n)], rtol=1e-6)
    np.testing.assert_allclose(np_(w.sim.geom_friction), [sim.model(i).geom_friction for i in range(n)], rtol=1e-6)
    for name in warp_backend.DERIVED_FIELDS:  # the constants mj_setConst derives from the masses
        got = np_(warp_backend.wp.to_torch(getattr(w.sim.m, name)))
        np.testing.assert_allclose(got, [getattr(sim.model(i), name) for i in range(n)], rtol=1e-5, err_msg=name)
    for steps in (c._task.episode_step, w.episode_step):  # env 0 truncates, 1 is pushed, 2 resamples
        steps[0], steps[1], steps[2] = go2.MAX_EPISODE_STEPS - 20, go2.PUSH_STEPS - 10, go2.COMMAND_RESAMPLE_STEPS - 5
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(50):
        if t == 25:  # a model parameter set explicitly on both: env 3's friction
            sim.model(3).geom_friction[:, 0] = 0.55
            sim.set_const(3)
            fr = np_(w.sim.geom_friction)
            fr[3, :, 0] = 0.55
            w.set_model_params(friction=fr)
        a = rng.normal(0.0, 0.5, (n, 12))
        oc, rc, tec, trc, ic = c.step(a)
        ow, rw, tew, trw, iw = w.step(torch.as_tensor(a, dtype=torch.float32, device=w.device))
        np.testing.assert_allclose(np_(ow), oc, atol=1e-4)
        np.testing.assert_allclose(np_(iw["final_obs"]), ic["final_obs"], atol=1e-4)
        np.testing.assert_allclose(np_(rw), rc, atol=5e-6)
        for k, v in ic["reward_terms"].items():
            np.testing.assert_allclose(np_(iw["reward_terms"][k]), v, atol=5e-6, err_msg=k)
        for k in ("energy", "energy_abs_torque", "energy_abs_actuator_force", "energy_mech_power", "torque_sq"):
            np.testing.assert_allclose(np_(iw[k]), ic[k], rtol=3e-4 if k == "energy_mech_power" else 1e-4, err_msg=k)
        np.testing.assert_allclose(np_(iw["amp_obs"]), ic["amp_obs"], atol=2e-3)
        np.testing.assert_array_equal(np_(tew), tec)
        np.testing.assert_array_equal(np_(trw), trc)
        np.testing.assert_array_equal(np_(iw["_episode"]), ic["_episode"])
        np.testing.assert_array_equal(np_(iw["episode"]["l"]), ic["episode"]["l"])
        np.testing.assert_allclose(np_(iw["episode"]["e"]), ic["episode"]["e"], rtol=1e-4)
        np.testing.assert_allclose(np_(iw["command"]), ic["command"], atol=1e-6)
        ends += int(ic["_episode"].sum())
        if t == 10:  # the push set env 1's base velocity (the same draw on both)
            np.testing.assert_allclose(np_(w.base_lin_vel()), c.base_lin_vel(), atol=1e-4)
    assert ends >= 1 and tec.dtype == bool
    c.close()


def test_warp_standing_and_demo_replay(warp_backend):
    """On the Warp backend: env 0 stands 5 s on zero actions; env 1 replays the 0.5 m/s trot of the
    demonstration generator (make_go2_demos) and reaches its speed without falling."""
    import torch
    import make_go2_demos as gen
    w = go2.make_vec_env(num_envs=2, seed=1, backend="warp", device="cpu", domain_randomization=False, obs_noise=False)
    w.reset()
    cmd = np.array([0.5, 0.0, 0.0])
    w.set_command(np.array([[0.0, 0.0, 0.0], cmd]))
    corr, heights, vels = np.zeros(3), [], []
    q = w.amp_obs()[1, :12].double().numpy()
    for i in range(int(5.0 / go2.DT)):
        t = i * go2.DT
        q_ref = gen.joint_targets(gen.foot_targets(t, cmd + corr, min(1.0, t / gen.RAMP)))
        act = np.zeros((2, 12))
        act[1] = (q_ref + gen.K_FB * (q_ref - q) - go2.DEFAULT_DOF_POS) / go2.ACTION_SCALE
        _, _, term, trunc, info = w.step(torch.as_tensor(act, dtype=torch.float32))
        assert not term.any() and not trunc.any()
        q = info["amp_obs"][1, :12].double().numpy()
        rot = warp_backend.quat_to_mat(w.sim.qpos[:, 3:7])[1].double().numpy()
        v = np.array([*(rot.T @ w.sim.qvel[1, :3].double().numpy())[:2], float(w.sim.qvel[1, 5])])
        corr = np.clip(corr + gen.K_SPEED * (cmd - v) * go2.DT, -1.0, 1.0)
        heights.append(float(w.sim.qpos[0, 2]))
        vels.append(v)
    heights, vels = np.array(heights), np.array(vels)
    assert 0.20 < heights[50:].min() and heights[50:].max() < 0.36 and np.ptp(heights[-50:]) < 0.005
    roll, pitch = warp_backend.roll_pitch(w.sim.qpos[:1, 3:7])
    assert abs(float(roll)) < 0.05 and abs(float(pitch)) < 0.05
    settled = int(gen.RAMP / go2.DT) + 25
    assert 0.4 < vels[settled:, 0].mean() < 0.6
    assert abs(vels[settled:, 1].mean()) < 0.1 and abs(vels[settled:, 2].mean()) < 0.1


def test_warp_contract_and_state_round_trip(warp_backend):
    import torch
    w = go2.make_vec_env(num_envs=2, seed=0, backend="warp", device="cpu", fixed_command=(0.5, 0.0, 0.0))
    obs, _ = w.reset()
    assert obs.shape == (2, 48) and obs.device.type == "cpu" and w.device.type == "cpu"
    assert w.single_observation_space.shape == (48,) and w.action_space.shape == (2, 12)
    assert (w.num_envs, w.obs_dim, w.act_dim, w.dt, w.kp, w.kd) == (2, 48, 12, go2.DT, go2.KP, go2.KD)
    np.testing.assert_array_equal(w.default_dof_pos, go2.DEFAULT_DOF_POS)
    obs, rew, te, tr, info = w.step(torch.zeros(2, 12))
    assert rew.shape == (2,) and te.dtype == torch.bool and tr.dtype == torch.bool
    assert set(info["reward_terms"]) == set(go2.REWARD_WEIGHTS)
    torch.testing.assert_close(rew, sum(v for k, v in info["reward_terms"].items() if k != "torque"))
    assert info["amp_obs"].shape == (2, 24) and info["final_obs"].shape == (2, 48)
    assert set(info["episode"]) >= {"r", "l", "e"} and info["_episode"].dtype == torch.bool
    assert w.feet_contact().shape == (2, 4) and w.feet_contact().dtype == torch.bool
    np.testing.assert_allclose(obs[:, 9:12].numpy(), [[1.0, 0.0, 0.0]] * 2)
    w.set_command([0.0, 0.0, 0.0])
    obs, *_ = w.step(np.zeros((2, 12)))  # numpy actions are accepted too
    assert torch.all(obs[:, 9:12] == 0)
    rng = np.random.default_rng(3)
    acts = torch.as_tensor(rng.normal(0, 0.5, (10, 2, 12)), dtype=torch.float32)
    st = w.get_state()
    first = [w.step(a) for a in acts]
    w2 = go2.make_vec_env(num_envs=2, seed=99, backend="warp", device="cpu")
    w2.reset()
    w2.set_state(st)
    for a, (o, r, *_rest) in zip(acts, first):
        o2, r2, *_ = w2.step(a)
        torch.testing.assert_close(o2, o, rtol=0, atol=0)
        torch.testing.assert_close(r2, r, rtol=0, atol=0)
    # the replayed graph of a policy step (the default) and kernel-by-kernel launches agree exactly
    runs = []
    for graph in (True, False):
        g = go2.make_vec_env(num_envs=2, seed=5, backend="warp", device="cpu", graph=graph)
        runs.append(torch.stack([g.reset()[0]] + [g.step(a)[0] for a in acts[:5]]))
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)
    bad = torch.zeros(2, 12)
    bad[1, 3] = float("nan")
    obs, rew, te, tr, info = w2.step(bad)  # a fault ends that env's episode, as on the C backends
    assert te.tolist() == [False, True] and info["physics_unstable"].tolist() == [False, True]
    assert info["_final_obs"][1] and torch.isfinite(obs).all() and rew[1] == 0 and info["energy"][1] == 0
    with pytest.raises(envs.EnvError, match="valid choices: cuda, cpu"):
        go2.make_vec_env(num_envs=1, backend="warp", device="tpu")
    with pytest.raises(envs.EnvError, match="needs backend='warp'"):
        go2.Go2VecEnv(num_envs=1, device="cuda")
