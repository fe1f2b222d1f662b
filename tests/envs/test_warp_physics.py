"""WarpPhysics (MuJoCo Warp on warp's CPU device) against MuJoCo C stepping copies of the same MjData.

Both start from the same float32 state (mocap frames of four clips, walking on the floor or held in
the air) and receive the same float32 controls for 10 control steps (60 physics steps). MuJoCo C
runs in float64, warp in float32, so they part by round-off that the dynamics amplify. The
tolerances follow from that:

* float32 carries ~7 digits: one step's round-off on |qpos| ~ 1 is ~1e-7, on |qvel| ~ 10 ~1e-6;
* with floor contacts the constraint solver stops (cost tolerance 1e-8) on an iterate that differs
  between the two arithmetics, and 60 substeps of stiff position servos amplify that ~100x; so
  positions (m, rad) agree to 1e-4 and velocities to 1e-2; actuator forces, ``kp * (target - q)``
  with kp up to ~400 N m/rad on this walker, to 400 * 1e-4.

Measured (free base / fixed base): qpos 3.5e-5 / 6.4e-6, qvel 1.5e-3 / 2.3e-4, body poses <= 3e-5,
actuator force 3.8e-3 / 1.8e-4; the error does not grow over the 10 steps. A wrong control (zeros
for one step) moves qpos by 0.18, 1800x the tolerance (``test_tolerance_catches``).
"""
import mujoco
import numpy as np
import pytest
import torch

pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")

from torchrl_mmppo.envs.physics.warp import WarpPhysics, solver_graph_conditional, warp_device  # noqa: E402
from torchrl_mmppo.envs.quaternion import quat_mul  # noqa: E402
from torchrl_mmppo.envs.root_assist import reference_velocity, root_assist_wrench  # noqa: E402

N, STEPS, S = 4, 10, 6
QPOS_TOL, QVEL_TOL, BODY_TOL = 1e-4, 1e-2, 1e-4
FORCE_TOL = 400 * QPOS_TOL
CLIPS, FRAMES = [0, 5, 11, 20], [3, 40, 10, 25]
LIFT = 0.3
ASSIST_GAINS = (5000.0, 800.0, 1000.0, 30.0)


@pytest.fixture(scope="module")
def physics(walker):
    return WarpPhysics(walker, N, device="cpu")


def _start(walker, library, lift=0.0, fixed=False):
    f = {k: v.double().numpy() for k, v in library.frame(torch.tensor(CLIPS), torch.tensor(FRAMES)).items()}
    m = walker.model
    qpos = np.tile(m.qpos0, (N, 1))
    qvel = np.zeros((N, m.nv))
    adr, values = walker.qpos(f["position"] + [0, 0, lift], f["quaternion"], f["joints"])
    qpos[:, adr] = values
    vadr, vvalues = walker.qvel(f["velocity"], f["angular_velocity"], f["joints_velocity"])
    qvel[:, vadr] = vvalues
    if fixed:
        qvel[:, walker.root_dofadr] = 0.0
    hold = np.clip(walker.pose_to_action(f["joints"]), -1, 1)
    act = np.zeros((N, m.na))
    act[:, m.actuator_actadr[walker.actuator_ids]] = hold
    ctrl = np.zeros((N, m.nu))
    ctrl[:, walker.actuator_ids] = hold
    f32 = lambda x: x.astype(np.float32).astype(np.float64)  # noqa: E731  both backends start from float32 values
    return f32(qpos), f32(qvel), f32(act), f32(ctrl)


def _controls(ctrl0, seed=0):
    rng = np.random.default_rng(seed)
    steps = np.clip(ctrl0 + 0.3 * rng.standard_normal((STEPS,) + ctrl0.shape), -1, 1)
    return steps.astype(np.float32).astype(np.float64)


def _root_targets(qpos0, k_step):
    """Root pose targets for the S+1 substep boundaries: a slow rise and yaw, unit quaternions."""
    a = (k_step * S + np.arange(S + 1))[:, None] * 0.002
    pos = qpos0[None, :, :3] + np.stack([a, 0.5 * a, 0.2 * a], -1)
    half = a / 2
    quat = np.concatenate([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], -1)
    quat = np.broadcast_to(quat[:, None, :], (S + 1, N, 4))
    return pos.astype(np.float32).astype(np.float64), quat.astype(np.float32).astype(np.float64)


def _assist_targets(qpos0, k_step):
    """Root assist references: the start pose drifting and turning slowly (a small yaw applied to each start)."""
    pos, yaw = _root_targets(qpos0, k_step)
    quat = quat_mul(torch.from_numpy(np.ascontiguousarray(yaw)), torch.from_numpy(qpos0[None, :, 3:7]).expand(S + 1, N, 4))
    return pos, quat.float().double().numpy()


def _assist_wrench(walker, d, targets, s, i):
    """The root assist's wrench on MjData ``d`` of env ``i`` before substep ``s`` (root_assist_wrench, float64)."""
    f64 = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))[None]  # noqa: E731
    (pos, quat), dt = targets, walker.model.opt.timestep
    vel_ref = reference_velocity(f64(pos[s, i]), f64(quat[s, i]), f64(pos[s + 1, i]), f64(quat[s + 1, i]), dt)
    return root_assist_wrench(f64(d.qpos[walker.root_qposadr]), f64(d.qvel[walker.root_dofadr]), f64(pos[s, i]),
                              f64(quat[s, i]), torch.tensor(ASSIST_GAINS, dtype=torch.float64), vel_ref)[0].numpy()


def _mujoco_c(walker, state, controls, fixed_targets=None, assist_targets=None):
    """Reference trajectory from MuJoCo C: per control step the backend contract, one MjData per env."""
    m = walker.model
    qpos, qvel, act, ctrl = state
    datas = [mujoco.MjData(m) for _ in range(N)]
    for i, d in enumerate(datas):
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = qpos[i], qvel[i], act[i], ctrl[i]
        mujoco.mj_forward(m, d)
    traj = []
    qa, da = walker.root_qposadr, walker.root_dofadr
    for k, u in enumerate(controls):
        targets = None if fixed_targets is None else fixed_targets(k)
        assist = None if assist_targets is None else assist_targets(k)
        for i, d in enumerate(datas):
            d.ctrl[:] = u[i]
            for s in range(S + 1):
                if targets is not None:
                    d.qpos[qa[:3]], d.qpos[qa[3:]], d.qvel[da] = targets[0][s, i], targets[1][s, i], 0.0
                if assist is not None:
                    d.xfrc_applied[walker.root_body_id] = _assist_wrench(walker, d, assist, s, i) if s < S else 0.0
                if s < S:
                    mujoco.mj_step(m, d)
            mujoco.mj_fwdPosition(m, d)
            mujoco.mj_fwdVelocity(m, d)
        traj.append({name: np.stack([getattr(d, name).copy() for d in datas])
                     for name in ("qpos", "qvel", "act", "xpos", "xquat", "xmat", "subtree_com", "actuator_force")})
    return traj


def _run_warp(physics, state, controls, fixed_targets=None, gains=None):
    ids = torch.arange(N)
    physics.reset_envs(ids, *(torch.from_numpy(x) for x in state))
    traj = []
    for k, u in enumerate(controls):
        targets = None
        if fixed_targets is not None:
            targets = tuple(torch.from_numpy(np.ascontiguousarray(x)).float() for x in fixed_targets(k))
        failed = physics.step(torch.from_numpy(u).float(), targets, gains)
        assert not failed.any(), f"step {k}: warp reported failed envs {failed.nonzero().flatten().tolist()}"
        traj.append({name: getattr(physics, name).double().numpy().copy()
                     for name in ("qpos", "qvel", "act", "xpos", "xquat", "xmat", "subtree_com", "actuator_force")})
    return traj


def _compare(ref, got):
    worst = {}
    for k, (r, g) in enumerate(zip(ref, got)):
        for name in r:
            err = float(np.abs(r[name] - g[name].reshape(r[name].shape)).max())
            worst[name] = max(worst.get(name, 0.0), err)
    return worst


def _assert_close(worst):
    assert worst["qpos"] < QPOS_TOL, worst
    assert worst["act"] < QPOS_TOL, worst
    assert worst["qvel"] < QVEL_TOL, worst
    for name in ("xpos", "xquat", "xmat", "subtree_com"):
        assert worst[name] < BODY_TOL, worst
    assert worst["actuator_force"] < FORCE_TOL, worst


@pytest.mark.parametrize("fixed", [False, True], ids=["free_base", "fixed_base"])
def test_matches_mujoco_c(walker, library, physics, fixed):
    state = _start(walker, library, lift=LIFT if fixed else 0.0, fixed=fixed)
    controls = _controls(state[3])
    targets = (lambda k: _root_targets(state[0], k)) if fixed else None
    ref = _mujoco_c(walker, state, controls, targets)
    got = _run_warp(physics, state, controls, targets)
    _assert_close(_compare(ref, got))
    if fixed:
        final = _root_targets(state[0], STEPS - 1)
        np.testing.assert_allclose(got[-1]["qpos"][:, walker.root_qposadr[:3]], final[0][-1], atol=1e-6)
        assert np.abs(got[-1]["qvel"][:, walker.root_dofadr]).max() == 0.0


def test_assisted_base_matches_mujoco_c(walker, library, physics):
    """The root assist's kernel against MuJoCo C stepping with the wrench of root_assist_wrench written before
    every substep (the floor contacts and the wrench on: the tolerances of the free base)."""
    state = _start(walker, library)
    controls = _controls(state[3])
    targets = lambda k: _assist_targets(state[0], k)  # noqa: E731
    ref = _mujoco_c(walker, state, controls, assist_targets=targets)
    got = _run_warp(physics, state, controls, targets, gains=torch.tensor(ASSIST_GAINS))
    _assert_close(_compare(ref, got))
    assert float(physics.xfrc_applied.abs().max()) == 0.0  # nothing of the assist outlives the step
    free = _run_warp(physics, state, controls)  # the assist moved the root: the comparison is not vacuous
    assert float(np.abs(free[-1]["qpos"][:, :3] - got[-1]["qpos"][:, :3]).max()) > 100 * QPOS_TOL


def test_tolerance_catches(walker, library, physics):
    """The tolerances are tight enough to see a wrong control or one substep too few."""
    state = _start(walker, library)
    controls = _controls(state[3])
    ref = _mujoco_c(walker, state, controls[:1])
    wrong = _run_warp(physics, state, controls[:1] * 0.0)
    assert _compare(ref, wrong)["qpos"] > 100 * QPOS_TOL


def test_reset_envs_touches_only_ids(walker, library, physics):
    state = _start(walker, library)
    physics.reset_envs(torch.arange(N), *(torch.from_numpy(x) for x in state))
    physics.step(torch.from_numpy(state[3]).float())
    before = {k: getattr(physics, k).clone() for k in ("qpos", "qvel", "act", "xpos")}
    ids = torch.tensor([2, 0])
    new = _start(walker, library, lift=0.5)
    physics.reset_envs(ids, *(torch.from_numpy(x[[1, 3]]) for x in new))
    for k, v in before.items():
        torch.testing.assert_close(getattr(physics, k)[[1, 3]], v[[1, 3]], rtol=0, atol=0)
    torch.testing.assert_close(physics.qpos[[2, 0]].double(), torch.from_numpy(new[0][[1, 3]]), rtol=0, atol=1e-7)
    # kinematics of the reset envs follow their new state: the root body sits at the root joint
    root = walker.root_body_id
    torch.testing.assert_close(physics.xpos[[2, 0], root], physics.qpos[[2, 0], :3], rtol=0, atol=1e-6)


def test_views_share_memory(physics):
    """State attributes are views of warp's arrays: a write through one is seen by the simulator."""
    ptr = physics.qpos.data_ptr()
    physics.step(physics.ctrl.clone())
    assert physics.qpos.data_ptr() == ptr
    assert physics.xmat.shape == (N, physics.walker.model.nbody, 9)


def test_state_dict_replays_exactly(walker, library, physics):
    state = _start(walker, library)
    physics.reset_envs(torch.arange(N), *(torch.from_numpy(x) for x in state))
    ctrl = torch.from_numpy(state[3]).float()
    physics.step(ctrl)
    saved = physics.state_dict()
    physics.step(ctrl)
    after = physics.state_dict()
    physics.step(-ctrl)  # wander off, then come back
    physics.load_state_dict(saved)
    physics.step(ctrl)
    for k, v in physics.state_dict().items():
        torch.testing.assert_close(v, after[k], rtol=0, atol=0, msg=k)
    with pytest.raises(KeyError, match="qacc_warmstart"):
        physics.load_state_dict({k: v for k, v in saved.items() if k != "qacc_warmstart"})


def test_nonfinite_state_fails_only_that_env(walker, library, physics):
    state = _start(walker, library)
    physics.reset_envs(torch.arange(N), *(torch.from_numpy(x) for x in state))
    physics.qvel[1, 10] = float("nan")
    before = physics.qpos[1].clone()
    failed = physics.step(torch.from_numpy(state[3]).float())
    assert failed.tolist() == [False, True, False, False]
    assert torch.isfinite(physics.qpos).all() and torch.isfinite(physics.qvel[[0, 2, 3]]).all()
    torch.testing.assert_close(physics.qpos[1], before, rtol=0, atol=0)  # the failed env keeps its state


def test_contact_pool_overflow_fails_every_world_and_raises(walker, library):
    """Too small a contact pool: mujoco_warp cannot say which world lost contacts, so every world fails, the
    pool's own counter counts the step once, and the task's read_flags raises naming the argument to raise."""
    small = WarpPhysics(walker, 2, device="cpu", nconmax=1, njmax=256)
    state = _start(walker, library)
    small.reset_envs(torch.arange(2), *(torch.from_numpy(x[:2]) for x in state))
    failed = small.step(torch.from_numpy(state[3][:2]).float())
    assert failed.all()
    assert small.overflow_count.tolist() == [0, 1]
    report = small.overflow_report()
    assert "contact pool shared by all 2 worlds" in report and "raise nconmax" in report
    assert "physics_kwargs: {nconmax: 2}" in report


def test_world_overflow_fails_only_that_world(walker, library):
    """A constraint buffer (per world) too small for a humanoid on the floor, not for one held in the air."""
    state = _start(walker, library)
    state[0][1, 2] += 1.0  # env 1 a metre up: no contacts
    small = WarpPhysics(walker, 2, device="cpu", njmax=30)
    small.reset_envs(torch.arange(2), *(torch.from_numpy(x[:2]) for x in state))
    before = small.qpos.clone()
    failed = small.step(torch.from_numpy(state[3][:2]).float())
    assert failed.tolist() == [True, False]
    torch.testing.assert_close(small.qpos[0], before[0], rtol=0, atol=0)  # rolled back
    assert not torch.equal(small.qpos[1], before[1])  # the other world went on
    assert small.overflow_count.tolist() == [1, 0]
    report = small.overflow_report()
    assert "1 world-step(s) overflowed their own buffers" in report and "raise njmax" in report


def test_task_raises_on_a_pool_overflow(library):
    from torchrl_mmppo.envs.mimic_task import MimicTask
    from torchrl_mmppo.envs.physics.warp import ContactPoolOverflow

    task = MimicTask(2, motion_library=library, backend="warp", nthread=1, seed=0, physics_kwargs={"nconmax": 1})
    task.reset()
    task.step(task.reference_action())
    with pytest.raises(ContactPoolOverflow, match=r"raise nconmax \(now nconmax=1"):
        task.read_flags()
    assert task.read_flags() == {"physics/buffer_overflows": 0.0}  # raised once per new pool overflow


def test_backend_options(walker):
    """What the backend sets on mujoco_warp's options (issue 32: determinism, prints, the solver loop)."""
    import mujoco_warp as mjw

    physics = WarpPhysics(walker, 1, device="cpu")
    opt = physics._m.opt
    assert opt.deterministic == int(mjw.DeterminismType.ALL)  # exact replay on a GPU too
    assert opt.warn_overflow == 0  # overflows are counted by _check_worlds, not printed per world
    assert opt.graph_conditional is True  # on the CPU the loop's condition is a host-memory read
    assert WarpPhysics(walker, 1, device="cpu", deterministic=False)._m.opt.deterministic == 0
    table = {(cuda, graph, nodes): solver_graph_conditional(cuda, graph, nodes)
             for cuda in (False, True) for graph in (False, True) for nodes in (False, True)}
    assert {k for k, v in table.items() if not v} == {(True, False, False), (True, False, True), (True, True, False)}


@pytest.mark.parametrize("mode", ["free", "fixed", "assist"])
def test_recorded_graph_matches_the_launches(walker, library, physics, mode):
    """The graph path (warp's CPU graph here, a CUDA graph on a GPU) against the kernel launches, bit for bit:
    control steps, a reset by ids, a masked reset and a state restore, replayed with new inputs each time."""
    graphed = WarpPhysics(walker, N, device="cpu", graph=True)
    state = _start(walker, library, lift=LIFT if mode == "fixed" else 0.0, fixed=mode == "fixed")
    other = _start(walker, library, lift=0.5)
    controls = _controls(state[3])
    gains = torch.tensor(ASSIST_GAINS) if mode == "assist" else None
    targets = {"free": None, "fixed": lambda k: _root_targets(state[0], k), "assist": lambda k: _assist_targets(state[0], k)}[mode]

    def run(p):
        out = []
        p.reset_envs(torch.arange(N), *(torch.from_numpy(x) for x in state))
        saved = None
        for k, u in enumerate(controls[:4]):
            tk = None if targets is None else tuple(torch.from_numpy(np.ascontiguousarray(x)).float() for x in targets(k))
            failed = p.step(torch.from_numpy(u).float(), tk, gains)
            out.append(torch.cat([p.qpos, p.qvel, p.xpos.flatten(1), failed[:, None].float()], 1).clone())
            if k == 0:
                p.reset_envs(torch.tensor([2]), *(torch.from_numpy(x[[1]]) for x in other))
                saved = p.state_dict()
            if k == 1:
                mask = torch.tensor([True, False, False, True])
                p.reset_masked(mask, *(torch.from_numpy(x).float() for x in other))
            if k == 2:
                p.load_state_dict(saved)
            out.append(torch.cat([p.qpos, p.qvel, p.xpos.flatten(1)], 1).clone())
        return out

    eager, replayed = run(physics), run(graphed)
    assert set(graphed._graphs) == {mode, "reset", "forward"}
    for k, (a, b) in enumerate(zip(eager, replayed)):
        torch.testing.assert_close(b, a, rtol=0, atol=0, msg=f"entry {k}")
    graphed.close()
    graphed.close()  # closing twice is harmless


def test_bad_input(walker, physics):
    m = walker.model
    with pytest.raises(ValueError, match=r"ctrl must have shape \[4, 56\]"):
        physics.step(torch.zeros(3, m.nu))
    with pytest.raises(ValueError, match="root_targets"):
        physics.step(torch.zeros(N, m.nu), (torch.zeros(S, N, 3), torch.zeros(S, N, 4)))
    with pytest.raises(ValueError, match=r"qvel must have shape \[1, 62\]"):
        physics.reset_envs(torch.tensor([0]), torch.zeros(1, m.nq), torch.zeros(2, m.nv), torch.zeros(1, m.na), torch.zeros(1, m.nu))
    with pytest.raises(ValueError, match="LongTensor"):
        physics.reset_envs(torch.tensor([0.0]), torch.zeros(1, m.nq), torch.zeros(1, m.nv), torch.zeros(1, m.na), torch.zeros(1, m.nu))
    with pytest.raises(ValueError, match="'cpu' or 'cuda"):
        warp_device("mps")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where no GPU is visible")
def test_cuda_without_gpu_is_a_clear_error(walker):
    with pytest.raises(ValueError, match="no CUDA GPU.*device='cpu'"):
        WarpPhysics(walker, 2, device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="torch and warp streams on a CUDA device")
def test_one_warp_stream_per_torch_stream(walker, library):
    """Work runs on torch's current stream through one warp Stream per torch stream, made once; the overflow
    read runs on it too; close() waits for the device before freeing Data."""
    physics = WarpPhysics(walker, 2, device="cuda")
    state = _start(walker, library)
    physics.reset_envs(torch.arange(2), *(torch.from_numpy(x[:2]) for x in state))
    for _ in range(3):
        physics.step(physics.ctrl.clone())
    assert len(physics._streams) == 1
    side = torch.cuda.Stream()
    with torch.cuda.stream(side):
        physics.step(physics.ctrl.clone())
        assert physics.overflow_report() is None
    assert len(physics._streams) == 2
    physics.step(physics.ctrl.clone())
    physics.close()
    assert physics._d is None


@pytest.mark.skipif(not torch.cuda.is_available(), reason="exact replay where GPU threads reorder contacts and sums")
def test_state_dict_replays_exactly_on_cuda(walker, library):
    physics = WarpPhysics(walker, N, device="cuda")
    state = _start(walker, library)
    physics.reset_envs(torch.arange(N, device="cuda"), *(torch.from_numpy(x).cuda() for x in state))
    ctrl = torch.from_numpy(state[3]).float().cuda()
    physics.step(ctrl)
    saved = physics.state_dict()
    for _ in range(3):
        physics.step(ctrl)
    after = physics.state_dict()
    physics.load_state_dict(saved)
    for _ in range(3):
        physics.step(ctrl)
    for k, v in physics.state_dict().items():
        torch.testing.assert_close(v, after[k], rtol=0, atol=0, msg=k)
    physics.close()
