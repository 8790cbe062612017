"""The batched MuJoCo fast path equals its plain step-loop reference bit for bit; divergence is reported."""

import mujoco
import numpy as np
import pytest

from pi2_dist.sim.mjsim import SimResult, Simulator, initial_state, quiet_mujoco_log

XML = """
<mujoco>
  <option timestep="0.002"><flag contact="disable"/></option>
  <worldbody>
    <body name="b1">
      <joint name="j1" type="hinge" axis="0 0 1" damping="0.01"/>
      <geom type="capsule" fromto="0 0 0 .5 0 0" size=".02" mass="1"/>
      <body name="b2" pos=".5 0 0">
        <joint name="j2" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 .5 0 0" size=".02" mass=".5"/>
        <site name="tip" pos=".5 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position joint="j1" kp="50" kv="2"/>
    <position joint="j2" kp="20" kv="1"/>
  </actuator>
  <sensor>
    <framepos name="tip" objtype="site" objname="tip"/>
    <accelerometer name="acc" site="tip"/>
  </sensor>
</mujoco>
"""


@pytest.fixture(autouse=True, scope="module")
def _no_mujoco_log_file():
    with quiet_mujoco_log():  # divergence tests would write MUJOCO_LOG.TXT into the working tree
        yield


@pytest.fixture(scope="module")
def sim():
    with Simulator(mujoco.MjModel.from_xml_string(XML)) as s:
        yield s


def controls(K, S, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.05, (K, S, 2)), axis=1)


def assert_same(a: SimResult, b: SimResult, k=slice(None), kb=slice(None)):
    for name in ("time", "qpos", "qvel", "act", "qacc", "sensordata", "ok"):
        assert np.array_equal(getattr(a, name)[k], getattr(b, name)[kb]), name


def test_fast_path_equals_step_loop_bitwise(sim):
    c = controls(6, 40)
    ref = sim.run_reference(c)
    for threads in (1, 2, 3):
        assert_same(sim.run(c, threads=threads), ref)
    assert ref.ok.all() and ref.reason == [""] * 6
    assert ref.qpos.shape == (6, 40, 2) and ref.sensor("tip").shape == (6, 40, 3)


def test_thread_pool_chunking_does_not_matter(sim):
    c = controls(45, 12, seed=7)  # 45 rollouts on 2 threads: chunks of 2, a remainder chunk
    ref = sim.run_reference(c)
    assert_same(sim.run(c, threads=2), ref)
    assert_same(sim.run(c[:23], threads=2), ref, slice(0, 23), slice(0, 23))


def test_batch_composition_does_not_matter(sim):
    c = controls(5, 30, seed=1)
    full = sim.run(c, threads=2)
    for k in range(5):
        assert_same(sim.run(c[k:k + 1]), full, slice(0, 1), slice(k, k + 1))
        assert_same(sim.run_reference(c[k]), full, slice(0, 1), slice(k, k + 1))
    rev = sim.run(c[::-1].copy(), threads=2)
    assert_same(rev, full, slice(None, None, -1))


def test_record_every_and_signals(sim):
    c = np.repeat(controls(3, 10, seed=2), 4, axis=1)  # held for 4 steps
    fine = sim.run(c)
    coarse = sim.run(c, record_every=4, threads=2)
    assert_same(coarse, sim.run_reference(c, record_every=4))
    assert np.array_equal(coarse.qpos, fine.qpos[:, 3::4])
    assert np.array_equal(coarse.time, fine.time[:, 3::4])
    np.testing.assert_allclose(coarse.time[0], 0.008 * np.arange(1, 11), rtol=1e-12)
    # qacc is the velocity change over the recording interval
    dv = np.diff(np.concatenate([np.zeros((3, 1, 2)), coarse.qvel], axis=1), axis=1)
    np.testing.assert_allclose(coarse.qacc, dv / 0.008, rtol=1e-12)
    # the tip sensor is evaluated at the recorded state: compare with forward kinematics
    m = sim.model
    d = mujoco.MjData(m)
    d.qpos[:] = coarse.qpos[1, 5]
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(coarse.sensor("tip")[1, 5], d.site_xpos[0], atol=1e-15)


def test_one_step_qacc_matches_mujoco_qacc():
    # Euler integrates joint damping implicitly (qvel then moves by more than h*qacc); without it
    # the recorded qacc is MuJoCo's qacc up to rounding.
    m = mujoco.MjModel.from_xml_string(XML)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    c = controls(1, 5, seed=3)
    with Simulator(m) as sim:
        res = sim.run(c)
    d = mujoco.MjData(m)
    for t in range(5):
        d.ctrl[:] = c[0, t]
        mujoco.mj_step(m, d)
        np.testing.assert_allclose(res.qacc[0, t], d.qacc, rtol=1e-6, atol=1e-9)


def test_empty_batch(sim):
    for res in (sim.run(np.zeros((0, 4, 2)), threads=2), sim.run_reference(np.zeros((0, 4, 2)))):
        assert res.qpos.shape == (0, 4, 2) and res.ok.shape == (0,) and res.reason == []


def test_initial_state_and_input_checks(sim):
    m = sim.model
    s0 = initial_state(m, qpos=[0.3, -0.2], qvel=[1.0, 0.0])
    c = controls(2, 8)
    res = sim.run(c, state0=s0, threads=2)
    assert_same(res, sim.run_reference(c, state0=np.stack([s0, s0])))
    with pytest.raises(ValueError, match="qpos must have shape"):
        initial_state(m, qpos=[0.0])
    with pytest.raises(ValueError, match=r"ctrl must be \(K,S,nu\) with nu=2"):
        sim.run(np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="multiple of record_every=3"):
        sim.run(np.zeros((2, 5, 2)), record_every=3)
    with pytest.raises(ValueError, match="state0 must be"):
        sim.run(np.zeros((2, 5, 2)), state0=np.zeros(3))
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        sim.run(np.zeros((2, 5, 2)), threads=0)
    with pytest.raises(KeyError, match="sensors: tip, acc"):
        res.sensor("nope")


@pytest.mark.parametrize("bad", ["nan_ctrl", "huge_ctrl", "nan_state"])
def test_divergence_is_reported_not_raised(sim, bad):
    c = controls(4, 60, seed=4)
    s0 = np.stack([initial_state(sim.model)] * 4)
    if bad == "nan_ctrl":
        c[1, 20:] = np.nan
    elif bad == "huge_ctrl":
        c[1, 10:] = 1e200
    else:
        s0[1, 2] = np.nan
    ref = sim.run_reference(c, state0=s0)
    for threads in (1, 2):
        assert_same(sim.run(c, state0=s0, threads=threads), ref)
    assert ref.ok.tolist() == [True, False, True, True]
    assert "diverged" in ref.reason[1]
    # the healthy rollouts are untouched by their diverged neighbour
    assert_same(sim.run(c[2:3], state0=s0[2]), ref, slice(0, 1), slice(2, 3))


def test_warning_in_last_step_is_seen(sim):
    c = controls(2, 10, seed=5)
    c[0, -1] = np.nan
    res = sim.run(c)
    assert res.ok.tolist() == [False, True]
    assert_same(res, sim.run_reference(c))


def test_quiet_log_restores_the_config():
    before = mujoco.MjLogConfig.get()
    with quiet_mujoco_log():
        inner = mujoco.MjLogConfig.get()
        assert not inner.logto_file and not inner.logto_console
    after = mujoco.MjLogConfig.get()
    assert (after.logto_file, after.logto_console, after.logfile) == (before.logto_file, before.logto_console, before.logfile)
