"""The warp kernels of :class:`~torchrl_mmppo.envs.physics.warp.WarpPhysics`: state save and check, root
targets and assist, masked resets. One thread per world; imported by ``warp.py`` only (it needs MuJoCo Warp).
"""
import warp as wp


@wp.kernel
def _save_state(
    qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float), act: wp.array2d(dtype=float),
    force: wp.array2d(dtype=float), overflow: wp.array(dtype=int),
    qpos0: wp.array2d(dtype=float), qvel0: wp.array2d(dtype=float), act0: wp.array2d(dtype=float),
    force0: wp.array2d(dtype=float),
):
    i = wp.tid()
    for j in range(qpos.shape[1]):
        qpos0[i, j] = qpos[i, j]
    for j in range(qvel.shape[1]):
        qvel0[i, j] = qvel[i, j]
    for j in range(act.shape[1]):
        act0[i, j] = act[i, j]
    for j in range(force.shape[1]):
        force0[i, j] = force[i, j]
    overflow[i] = 0


@wp.kernel
def _hold_root(
    k: int, qadr: int, dadr: int, pos: wp.array3d(dtype=float), quat: wp.array3d(dtype=float),
    qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float),
):
    i = wp.tid()
    for j in range(3):
        qpos[i, qadr + j] = pos[k, i, j]
    for j in range(4):
        qpos[i, qadr + 3 + j] = quat[k, i, j]
    for j in range(6):
        qvel[i, dadr + j] = 0.0


@wp.func
def _rotation_between(rw: float, rx: float, ry: float, rz: float, qw: float, qx: float, qy: float, qz: float):
    # axis-angle vector of r * conj(q), the shortest way round (root_assist._axis_angle)
    ew = rw * qw + rx * qx + ry * qy + rz * qz
    e = wp.vec3(-rw * qx + rx * qw - ry * qz + rz * qy, -rw * qy + rx * qz + ry * qw - rz * qx,
                -rw * qz - rx * qy + ry * qx + rz * qw)
    if ew < 0.0:
        ew = -ew
        e = -e
    s = wp.length(e)
    return e * (2.0 * wp.atan2(s, ew) / wp.max(s, 1e-30))


@wp.kernel
def _assist_root(
    k: int, qadr: int, dadr: int, body: int, dt: float, pos: wp.array3d(dtype=float), quat: wp.array3d(dtype=float),
    gains: wp.array(dtype=float), qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float),
    xfrc: wp.array2d(dtype=wp.spatial_vector),
):
    # root_assist_wrench (envs/root_assist.py) of world i toward target k, into the root body's xfrc_applied
    i = wp.tid()
    qw, qx, qy, qz = qpos[i, qadr + 3], qpos[i, qadr + 4], qpos[i, qadr + 5], qpos[i, qadr + 6]
    rot_err = _rotation_between(quat[k, i, 0], quat[k, i, 1], quat[k, i, 2], quat[k, i, 3], qw, qx, qy, qz)
    w_ref = _rotation_between(quat[k + 1, i, 0], quat[k + 1, i, 1], quat[k + 1, i, 2], quat[k + 1, i, 3],
                              quat[k, i, 0], quat[k, i, 1], quat[k, i, 2], quat[k, i, 3]) / dt
    p_ref = wp.vec3(pos[k, i, 0], pos[k, i, 1], pos[k, i, 2])
    v_ref = (wp.vec3(pos[k + 1, i, 0], pos[k + 1, i, 1], pos[k + 1, i, 2]) - p_ref) / dt
    u = wp.vec3(qx, qy, qz)
    w_local = wp.vec3(qvel[i, dadr + 3], qvel[i, dadr + 4], qvel[i, dadr + 5])
    t = 2.0 * wp.cross(u, w_local)
    w = w_local + qw * t + wp.cross(u, t)  # R(q) w_local
    p = wp.vec3(qpos[i, qadr], qpos[i, qadr + 1], qpos[i, qadr + 2])
    v = wp.vec3(qvel[i, dadr], qvel[i, dadr + 1], qvel[i, dadr + 2])
    f = gains[0] * (p_ref - p) + gains[1] * (v_ref - v)
    tq = gains[2] * rot_err + gains[3] * (w_ref - w)
    xfrc[i, body] = wp.spatial_vector(f[0], f[1], f[2], tq[0], tq[1], tq[2])


@wp.kernel
def _clear_root_wrench(body: int, xfrc: wp.array2d(dtype=wp.spatial_vector)):
    i = wp.tid()
    xfrc[i, body] = wp.spatial_vector(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@wp.kernel
def _check_worlds(
    world_bits: int, pool_bits: int, overflow: wp.array(dtype=int),
    qpos0: wp.array2d(dtype=float), qvel0: wp.array2d(dtype=float), act0: wp.array2d(dtype=float),
    force0: wp.array2d(dtype=float),
    qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float), act: wp.array2d(dtype=float),
    force: wp.array2d(dtype=float), warmstart: wp.array2d(dtype=float),
    failed: wp.array(dtype=wp.bool), overflow_count: wp.array(dtype=wp.int64), overflow_kinds: wp.array(dtype=int),
):
    # overflow_count[0]: world-steps with an overflow of the world's own buffers; [1]: steps on which the
    # contact pool shared by all worlds overflowed (mujoco_warp flags every world: which lost contacts is unknown)
    i = wp.tid()
    finite = bool(True)
    for j in range(qpos.shape[1]):
        if not wp.isfinite(qpos[i, j]):
            finite = False
    for j in range(qvel.shape[1]):
        if not wp.isfinite(qvel[i, j]):
            finite = False
    for j in range(act.shape[1]):
        if not wp.isfinite(act[i, j]):
            finite = False
    own = overflow[i] & world_bits
    pooled = overflow[i] & pool_bits
    if own != 0:
        wp.atomic_add(overflow_count, 0, wp.int64(1))
        wp.atomic_or(overflow_kinds, 0, own)
    if pooled != 0 and i == 0:
        wp.atomic_add(overflow_count, 1, wp.int64(1))
        wp.atomic_or(overflow_kinds, 0, pooled)
    bad = (not finite) or own != 0 or pooled != 0
    failed[i] = bad
    if bad:
        for j in range(qpos.shape[1]):
            qpos[i, j] = qpos0[i, j]
        for j in range(qvel.shape[1]):
            qvel[i, j] = qvel0[i, j]
            warmstart[i, j] = 0.0
        for j in range(act.shape[1]):
            act[i, j] = act0[i, j]
        for j in range(force.shape[1]):
            force[i, j] = force0[i, j]


@wp.func
def _reset_world(
    i: int, r: int, qpos_in: wp.array2d(dtype=float), qvel_in: wp.array2d(dtype=float),
    act_in: wp.array2d(dtype=float), ctrl_in: wp.array2d(dtype=float),
    qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float), act: wp.array2d(dtype=float),
    ctrl: wp.array2d(dtype=float), warmstart: wp.array2d(dtype=float), qacc: wp.array2d(dtype=float),
    act_dot: wp.array2d(dtype=float), qfrc_applied: wp.array2d(dtype=float), time: wp.array(dtype=float),
    overflow: wp.array(dtype=int), failed: wp.array(dtype=wp.bool),
):
    # world i takes row r of the new state; solver warm start, accelerations and applied forces cleared
    for j in range(qpos.shape[1]):
        qpos[i, j] = qpos_in[r, j]
    for j in range(qvel.shape[1]):
        qvel[i, j] = qvel_in[r, j]
        warmstart[i, j] = 0.0
        qacc[i, j] = 0.0
        qfrc_applied[i, j] = 0.0
    for j in range(act.shape[1]):
        act[i, j] = act_in[r, j]
        act_dot[i, j] = 0.0
    for j in range(ctrl.shape[1]):
        ctrl[i, j] = ctrl_in[r, j]
    time[i] = 0.0
    overflow[i] = 0
    failed[i] = False


@wp.kernel
def _reset_masked_worlds(
    mask: wp.array(dtype=wp.bool), qpos_in: wp.array2d(dtype=float), qvel_in: wp.array2d(dtype=float),
    act_in: wp.array2d(dtype=float), ctrl_in: wp.array2d(dtype=float),
    qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float), act: wp.array2d(dtype=float),
    ctrl: wp.array2d(dtype=float), warmstart: wp.array2d(dtype=float), qacc: wp.array2d(dtype=float),
    act_dot: wp.array2d(dtype=float), qfrc_applied: wp.array2d(dtype=float), time: wp.array(dtype=float),
    overflow: wp.array(dtype=int), failed: wp.array(dtype=wp.bool),
):
    # the worlds where mask is True take their row of the new state: no ids, no host round trip
    i = wp.tid()
    if mask[i]:
        _reset_world(i, i, qpos_in, qvel_in, act_in, ctrl_in, qpos, qvel, act, ctrl, warmstart, qacc, act_dot, qfrc_applied, time, overflow, failed)
