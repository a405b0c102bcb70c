"""dm_control wrappers: energy against an independent computation, dims, API, seeding, errors."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from dm_control import suite
from gymnasium.utils.env_checker import check_env

import envs
from envs.energy import EnergyMeter

PAPER_DMC = {
    "dog-stand": (223, 38), "dog-walk": (223, 38), "dog-trot": (223, 38), "dog-run": (223, 38),
    "quadruped-walk": (78, 12), "quadruped-run": (78, 12),
}


def expected_force_velocity(physics):
    """Actuator force and velocity from the physics state alone (no actuator_force/velocity read).

    force = gain * (act if the actuator has activation dynamics else clamped ctrl)
            + bias0 + bias1 * length + bias2 * velocity, clamped to the force range;
    length/velocity = gear * joint qpos/qvel, or gear * tendon length/velocity.
    """
    m, d = physics.model, physics.data
    JOINT, TENDON = int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_TENDON)
    HINGE, SLIDE = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    nu = m.nu
    force, vel = np.zeros(nu), np.zeros(nu)
    for i in range(nu):
        gear = m.actuator_gear[i, 0]
        tid = m.actuator_trnid[i, 0]
        if m.actuator_trntype[i] == JOINT:
            assert m.jnt_type[tid] in (HINGE, SLIDE)
            length = gear * d.qpos[m.jnt_qposadr[tid]]
            vel[i] = gear * d.qvel[m.jnt_dofadr[tid]]
        elif m.actuator_trntype[i] == TENDON:
            length = gear * d.ten_length[tid]
            vel[i] = gear * d.ten_velocity[tid]
        else:
            raise AssertionError("unexpected transmission")
        if m.actuator_dyntype[i] != int(mujoco.mjtDyn.mjDYN_NONE):
            inp = d.act[m.actuator_actadr[i]]
        else:
            inp = d.ctrl[i]
            if m.actuator_ctrllimited[i]:
                inp = np.clip(inp, *m.actuator_ctrlrange[i])
        assert m.actuator_gaintype[i] == int(mujoco.mjtGain.mjGAIN_FIXED)
        f = m.actuator_gainprm[i, 0] * inp
        if m.actuator_biastype[i] == int(mujoco.mjtBias.mjBIAS_AFFINE):
            b = m.actuator_biasprm[i]
            f += b[0] + b[1] * length + b[2] * vel[i]
        if m.actuator_forcelimited[i]:
            f = np.clip(f, *m.actuator_forcerange[i])
        force[i] = f
    return force, vel


@pytest.mark.parametrize("env_id", ["dog-run", "quadruped-walk", "cheetah-run"])
def test_energy_matches_independent_computation(env_id):
    domain, task = env_id.split("-")
    env = envs.make_env(env_id, seed=3)
    base = env.unwrapped
    env.reset()
    raw = suite.load(domain, task, task_kwargs={"random": 0})
    raw.reset()
    raw.physics.set_state(base.physics.get_state())
    raw.physics.data.act[:] = base.physics.data.act
    raw.physics.forward()
    low, high = raw.action_spec().minimum, raw.action_spec().maximum
    rng = np.random.default_rng(0)
    n_sub = raw._n_sub_steps
    gears = raw.physics.model.actuator_gear[:, 0]
    if env_id == "cheetah-run":
        assert np.any(gears != 1.0)
    for t in range(30):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, reward, term, trunc, info = env.step(a)
        ctrl = low + (a.astype(np.float64) + 1.0) / 2.0 * (high - low)
        raw.task.before_step(ctrl, raw.physics)
        abs_sum = torque_sum = mech_sum = 0.0
        for _ in range(n_sub):
            f, v = expected_force_velocity(raw.physics)
            abs_sum += np.abs(f).sum()
            torque_sum += np.abs(gears * f).sum()  # the generalised force at the joint / tendon
            mech_sum += np.abs(f * v).sum()
            raw.physics.step(1)
        raw.task.after_step(raw.physics)
        assert info["energy_abs_actuator_force"] == pytest.approx(abs_sum / n_sub, rel=1e-9, abs=1e-9)
        assert info["energy_abs_torque"] == pytest.approx(torque_sum / n_sub, rel=1e-9, abs=1e-9)
        assert info["energy_mech_power"] == pytest.approx(mech_sum / n_sub, rel=1e-9, abs=1e-9)
        assert info["energy"] == info["energy_abs_torque"]
        if env_id == "cheetah-run":  # gears != 1: the two torque modes differ by the gear
            assert info["energy_abs_torque"] != pytest.approx(info["energy_abs_actuator_force"], rel=1e-3)
        else:  # dog, quadruped: gear 1, the modes are the same number (no paper number moves)
            assert info["energy_abs_torque"] == info["energy_abs_actuator_force"]
        # the wrapper's dynamics are dm_control's own (ctrl mapped by an algebraically equal formula)
        raw_obs = np.concatenate([np.asarray(x, np.float32).ravel()
                                  for x in raw.task.get_observation(raw.physics).values()])
        np.testing.assert_allclose(obs, raw_obs, rtol=1e-5, atol=1e-5)
        assert reward == pytest.approx(float(raw.task.get_reward(raw.physics)), rel=1e-9, abs=1e-12)
    # the physical torque is what MuJoCo applies at the joints: for cheetah's hinge actuators
    # (one joint each) gear * actuator_force equals qfrc_actuator at the actuated dofs
    if env_id == "cheetah-run":
        d, m = base.physics.data, base.physics.model
        dofs = m.jnt_dofadr[m.actuator_trnid[:, 0]]
        np.testing.assert_allclose(gears * d.actuator_force, d.qfrc_actuator[dofs], rtol=1e-9, atol=1e-9)
        assert not np.isclose(np.abs(d.qfrc_actuator).sum(), np.abs(d.actuator_force).sum())


def test_mech_power_mode_and_weights():
    e1 = envs.make_env("cheetah-run", seed=1, energy="mech_power")
    w = np.arange(1, 7, dtype=np.float64)
    e2 = envs.make_env("cheetah-run", seed=1, energy_weights=w)
    e1.reset(); e2.reset()
    a = np.full(6, 0.5, np.float32)
    _, _, _, _, i1 = e1.step(a)
    _, _, _, _, i2 = e2.step(a)
    assert i1["energy"] == i1["energy_mech_power"] != i1["energy_abs_torque"]
    f = np.abs(e2.unwrapped.physics.data.actuator_force)  # cheetah: 1 substep, force is that step's
    gear = e2.unwrapped.physics.model.actuator_gear[:, 0]
    assert i2["energy"] == pytest.approx(float((gear * f) @ w))
    assert i2["energy_abs_actuator_force"] == pytest.approx(float(f @ w))
    assert i2["energy"] != pytest.approx(i1["energy_abs_torque"])


def test_energy_meter_averages_substeps():
    m = EnergyMeter(2, "abs_torque", [1.0, 2.0])
    m.add(np.array([1.0, -1.0]), np.array([2.0, 0.0]))
    m.add(np.array([-3.0, 0.0]), np.array([1.0, 5.0]))
    out = m.read()
    assert out["energy_abs_torque"] == pytest.approx(((1 + 2) + 3) / 2)
    assert out["energy_mech_power"] == pytest.approx((2 + 3) / 2)
    assert m.read()["energy"] == 0.0  # reset after read
    g = EnergyMeter(2, "abs_torque", [1.0, 2.0], gear=[3.0, -0.5])
    g.add(np.array([1.0, -1.0]), np.array([2.0, 0.0]))
    out = g.read()
    assert out["energy_abs_torque"] == pytest.approx(3 * 1 + 2 * 0.5 * 1)
    assert out["energy_abs_actuator_force"] == pytest.approx(1 + 2 * 1)
    af = EnergyMeter(2, "abs_actuator_force", gear=[3.0, 1.0])
    af.add(np.array([1.0, -1.0]), np.array([0.0, 0.0]))
    assert af.read()["energy"] == pytest.approx(2.0)


@pytest.mark.parametrize("env_id,dims", sorted(PAPER_DMC.items()))
def test_paper_task_dims(env_id, dims):
    env = envs.make_env(env_id)
    obs, _ = env.reset()
    assert env.observation_space.shape == (dims[0],) and obs.shape == (dims[0],)
    assert obs.dtype == np.float32
    assert env.action_space.shape == (dims[1],)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)


@pytest.mark.parametrize("env_id", ["quadruped-walk", "cartpole-balance", "point_mass-easy"])
def test_check_env(env_id):
    check_env(envs.make_env(env_id, record_stats=False), skip_render_check=True)


def test_gymnasium_make_and_truncation():
    env = gym.make("pegrad/point_mass-easy-v0")
    env.reset(seed=0)
    steps, info, trunc, term = 0, {}, False, False
    while not (trunc or term):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
    assert trunc and not term and steps == 1000
    assert "energy" in info


def test_episode_statistics():
    env = envs.make_env("point_mass-easy", seed=0)
    env.reset()
    ret = e = 0.0
    n = 0
    while True:
        _, r, term, trunc, info = env.step(env.action_space.sample())
        ret += r; e += info["energy"]; n += 1
        if term or trunc:
            break
        assert "episode" not in info
    ep = info["episode"]
    assert ep["l"] == n == 1000
    assert ep["r"] == pytest.approx(ret) and ep["e"] == pytest.approx(e)
    assert ep["e_mean"] == pytest.approx(e / n)


def rollout(env_id, seed, n=200):
    env = envs.make_env(env_id, seed=seed)
    obs, _ = env.reset()
    rng = np.random.default_rng(123)  # same actions for every seed
    out = [obs]
    rews, ens = [], []
    for _ in range(n):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append(obs); rews.append(r); ens.append(info["energy"])
        if term or trunc:
            obs, _ = env.reset()
    return np.array(out), np.array(rews), np.array(ens)


@pytest.mark.parametrize("env_id", ["quadruped-walk", "cheetah-run"])
def test_seeding(env_id):
    a, b, c = rollout(env_id, 7), rollout(env_id, 7), rollout(env_id, 8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])
    # reset(seed=...) reseeds as well
    env = envs.make_env(env_id, seed=0)
    o1, _ = env.reset(seed=42)
    env.step(env.action_space.sample())
    o2, _ = env.reset(seed=42)
    np.testing.assert_array_equal(o1, o2)


def test_bad_inputs_are_clear():
    with pytest.raises(envs.EnvError, match=r"unknown env id 'dgo-run' \(did you mean dog-run.*valid choices: .*quadruped-walk"):
        envs.make_env("dgo-run")
    with pytest.raises(envs.EnvError, match="valid choices"):
        envs.make_env("dog-sprint")
    with pytest.raises(envs.EnvError, match="valid choices"):
        envs.make_env(3)
    with pytest.raises(ValueError, match="unknown energy mode 'torque'; valid choices: abs_torque, abs_actuator_force, mech_power"):
        envs.make_env("dog-run", energy="torque")
    with pytest.raises(ValueError, match="has 2 entries but the model has 38 actuators"):
        envs.make_env("dog-run", energy_weights=[1.0, 2.0])
    with pytest.raises(ValueError, match="non-negative"):
        envs.make_env("cheetah-run", energy_weights=[1, 1, 1, 1, 1, -1])


def test_list_envs_covers_paper_and_suite():
    ids = envs.list_envs()
    for t in envs.PAPER_TASKS:
        assert t in ids
    assert set(f"{d}-{t}" for d, t in suite.ALL_TASKS) <= set(ids)


@pytest.mark.parametrize("env_id", ["dog-run", "cheetah-run"])
def test_snapshot_restores_mid_episode_exactly(env_id):
    import pickle

    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (40,) + envs.make_env(env_id).action_space.shape).astype(np.float32)
    a = envs.make_env(env_id, seed=5)
    a.reset()
    for x in acts[:20]:
        a.step(x)
    state = pickle.loads(pickle.dumps(envs.env_state(a)))
    b = envs.restore_env(envs.make_env(env_id, seed=99), state)
    for x in acts[20:]:
        oa, ra, _, _, ia = a.step(x)
        ob, rb, _, _, ib = b.step(x)
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and ia["energy"] == ib["energy"]
    assert a.get_stats_state() == b.get_stats_state()
    np.testing.assert_array_equal(a.reset()[0], b.reset()[0])  # RNG streams restored too
