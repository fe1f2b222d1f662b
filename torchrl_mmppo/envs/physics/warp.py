"""Physics backend ``"warp"``: N CMU humanoids stepped by MuJoCo Warp, state shared with torch.

:class:`WarpPhysics` holds one ``mujoco_warp`` model and one ``Data`` with ``nworld = num_envs``
(``mujoco_warp.put_model`` / ``put_data``, float32, the solver options of the MuJoCo model). Every
state attribute (``qpos``, ``qvel``, ``act``, ``ctrl``, ``xpos``, ``xquat``, ``xmat``,
``subtree_com``, ``actuator_force``) is a ``wp.to_torch`` view of the warp array: torch reads and
writes the simulator's memory, nothing is copied, and on a GPU nothing leaves it.

One control step is a fixed sequence of kernels: save the state, ``n_substeps`` calls of
``mujoco_warp.step`` (in fixed-base mode the root is set to the target pose with zero velocity
before each substep and after the last one; with the root assist the root body's ``xfrc_applied`` is
set to the assist's wrench before each substep, from the scaled gains in a device array, and zeroed
after the last), check every world, then kinematics and centre of mass at the new state. A reset
(by ids or by mask) is one masked kernel and the forward position and velocity stages, reading its
inputs from buffers at fixed addresses. On a CUDA device each sequence (the control step per base
mode, the reset, the forward pass of a state restore) is captured once as a CUDA graph
(``wp.ScopedCapture``) and replayed on torch's current stream, so a step or a reset is one graph
launch; on warp's CPU device the kernels are launched one by one (slow, for tests and CI), and
``graph=True`` records warp's CPU graph instead, which the tests compare with the launches bit for
bit. The step never waits for the host.

Options set on mujoco_warp's model: ``deterministic = ALL`` (contacts and constraint rows sorted,
float atomics order-invariant), because GPU threads otherwise add contacts and solver sums in a
different order each run and a saved state would not replay exactly; ``warn_overflow = 0`` (this
backend counts overflows; mujoco_warp would print once per world from inside the graph); and
``graph_conditional`` from :func:`solver_graph_conditional` (no per-iteration host read outside a
graph). The model stepped has its sensors disabled (:mod:`~torchrl_mmppo.envs.physics.profiles`).

Failures never pass silently. A world whose state turns non-finite, or whose own buffers
overflowed during the step (``Data.overflow``: more than ``njmax`` constraint rows, a CCD or EPA
buffer), gets its state from before the step back and is reported in the returned mask, so the task
terminates it while the others go on. The contacts are one pool of ``nconmax * num_envs`` shared
by all worlds, and mujoco_warp compares its global counters (broadphase pairs, contacts) with the
pool and flags every world: nothing says which world lost contacts, so every world is rolled back
and terminated, the step is counted apart, and the task's ``read_flags`` raises
:class:`ContactPoolOverflow` naming ``nconmax``. Overflows are counted on the device
(:attr:`WarpPhysics.overflow_count`); :meth:`WarpPhysics.overflow_report` names the kinds and the
argument to raise (it reads the device, so call it once per iteration, not per step).

Buffer sizes, from what mujoco_warp counts (``benchmarks/warp_contact_counts.py``, warp's CPU device,
16 worlds from mocap starts, 360 physics steps each of random actions, of the held reference plus
noise and of random actions after a 0.3 m drop, profiles ``dm_control`` and ``fast``; every humanoid
fell and lay on the floor): the most broadphase pairs in one world was 52, contacts 19, constraint
rows 62 (pyramidal cones; 48 elliptic). ``nconmax=128`` keeps the pool's average above twice the
largest single world's pair count, so it overflows only if the worlds together need more than twice
their worst; ``njmax=256`` is four times the most rows.

Solver iteration limits (``ITERATIONS``, ``LS_ITERATIONS``) are not failures: MuJoCo C also returns
the last iterate when the limit is reached.
"""
from __future__ import annotations

import gc
import logging
from typing import ClassVar

import mujoco
import torch

try:
    import mujoco_warp as mjw
    import warp as wp
except ImportError as err:  # pragma: no cover - exercised where the extra is missing
    raise ImportError(
        "the 'warp' physics backend needs MuJoCo Warp: pip install 'torchrl-mmppo[gpu]' "
        f"(mujoco-warp and warp-lang); import failed with: {err}"
    ) from err

from torchrl_mmppo.envs.physics.base import PhysicsBackend
from torchrl_mmppo.envs.physics.warp_kernels import (
    _assist_root, _check_worlds, _clear_root_wrench, _hold_root, _reset_masked_worlds, _save_state,
)
from torchrl_mmppo.envs.walker import WalkerModel

__all__ = ["WarpPhysics", "BUFFER_OVERFLOWS", "ContactPoolOverflow", "solver_graph_conditional", "warp_device"]

logger = logging.getLogger(__name__)
# warp prints a start-up banner and one line per kernel module it loads to stdout (INFO), which would
# cut into the trainer's progress and a user's output; set wp.config.log_level = wp.LOG_INFO to see them
wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)

# Overflows of fixed-size buffers: the physics of that world is wrong. Solver iteration limits are not.
BUFFER_OVERFLOWS = int(mjw.OverflowType.ALL) & ~int(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
# mujoco_warp compares the global pair / contact counters with the pool (nconmax * nworld) and flags every
# world; the others (NEFC, NJMAX_NNZ, CCD, EPA_HORIZON) are a world's own
POOL_OVERFLOWS = int(mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE)
WORLD_OVERFLOWS = BUFFER_OVERFLOWS & ~POOL_OVERFLOWS
NCONMAX, NJMAX = 128, 256  # per world; sized in the module docstring
_OVERFLOW_FIX = {
    "NEFC": "njmax", "NJMAX_NNZ": "njmax", "BROADPHASE": "nconmax", "NARROWPHASE": "nconmax",
    "CCD": "nconmax", "EPA_HORIZON": "nconmax",
}


def warp_device(device) -> tuple[torch.device, str]:
    """The torch device and the warp device name of ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...).

    Raises ``ValueError`` for a CUDA device where torch or warp sees no GPU, naming the fix.

    Example:
        >>> warp_device("cpu")
        (device(type='cpu'), 'cpu')
    """
    dev = torch.device(device)
    if dev.type == "cpu":
        return dev, "cpu"
    if dev.type != "cuda":
        raise ValueError(f"the warp backend runs on 'cpu' or 'cuda[:index]', got device={str(device)!r}")
    if not torch.cuda.is_available():
        raise ValueError(
            f"device={str(device)!r} but torch sees no CUDA GPU (torch {torch.__version__}, "
            "torch.cuda.is_available() is False): use device='cpu', or install a CUDA build of torch on a GPU machine"
        )
    index = torch.cuda.current_device() if dev.index is None else dev.index
    if index >= torch.cuda.device_count():
        raise ValueError(f"device={str(device)!r} but only {torch.cuda.device_count()} CUDA device(s) are visible")
    if not wp.is_cuda_available():
        raise ValueError(
            f"device={str(device)!r}: torch sees a GPU but warp finds no CUDA driver (warp {wp.config.version}); "
            "check the NVIDIA driver, or use device='cpu'"
        )
    return torch.device("cuda", index), f"cuda:{index}"


class ContactPoolOverflow(RuntimeError):
    """The contact pool shared by all worlds overflowed: some worlds lost contacts, which ones is unknown."""


def solver_graph_conditional(is_cuda: bool, use_graph: bool, conditional_nodes: bool) -> bool:
    """The ``opt.graph_conditional`` of mujoco_warp's solver loop (``wp.capture_while``) for a device and graph use.

    With it the loop stops once every world converged: inside a CUDA graph as a conditional node
    (CUDA 12.4+), on the CPU by reading its condition from host memory. Outside a graph on a CUDA
    device that read is a host synchronisation per iteration, so there (and in a graph without
    conditional nodes) the solver runs its ``iterations`` launches instead, converged worlds idling.

    Example:
        >>> solver_graph_conditional(is_cuda=True, use_graph=False, conditional_nodes=True)
        False
    """
    if not is_cuda:
        return True
    return use_graph and conditional_nodes


class WarpPhysics(PhysicsBackend):
    """``num_envs`` CMU humanoids on MuJoCo Warp (float32), their state as torch views on ``device``.

    The backend ``"warp"`` of the physics contract (see the module docstring): ``reset_envs`` writes
    chosen worlds and computes their kinematics and velocities; ``step`` advances every world one
    control step (``n_substeps`` physics steps with ``ctrl`` held) and returns the failure mask.

    Args:
        walker: the walker model (``build_walker_model()``).
        num_envs: number of worlds.
        device: ``"cpu"`` (warp's CPU device: slow, for tests) or ``"cuda[:index]"``.
        n_substeps: physics steps per control step.
        nthread: accepted for the common backend signature; warp schedules its own threads.
        nconmax: contacts allocated per world (pooled over worlds).
        njmax: constraint rows allocated per world.
        physics_profile: the option overrides of :mod:`~torchrl_mmppo.envs.physics.profiles`.
        deterministic: mujoco_warp's ``opt.deterministic`` = ``ALL`` (sorted contacts and constraint rows,
            order-invariant float atomics), so that the same state and controls give the same next state
            on a GPU too (exact replay, exact resume); ``False``: ``NONE``, faster on a GPU, replay exact on
            the CPU only.
        graph: replay the control step and the reset as recorded graphs (``None``: on a CUDA device with
            warp's memory pool, a CUDA graph; ``True`` on the CPU: warp's CPU graph, for tests).

    Attributes:
        qpos, qvel, act, ctrl, actuator_force: ``[N, nq]``, ``[N, nv]``, ``[N, na]``, ``[N, nu]``, ``[N, nu]``.
        qacc_warmstart: ``[N, nv]``, the constraint solver's warm start (part of the saved state).
        xpos, xquat, xmat, subtree_com: ``[N, nbody, 3]``, ``[N, nbody, 4]``, ``[N, nbody, 9]`` (row-major), ``[N, nbody, 3]``.
        overflow_count: long ``[2]``: world-steps that failed on an overflow of a world's own buffers, and
            steps on which the contact pool of all worlds overflowed (every world failed), since construction.

    Example:
        >>> import torch
        >>> from torchrl_mmppo.envs.walker import build_walker_model
        >>> walker = build_walker_model()
        >>> physics = WarpPhysics(walker, 2, device="cpu")
        >>> m = walker.model
        >>> qpos = torch.tensor(m.qpos0, dtype=torch.float32).repeat(2, 1)
        >>> qpos[:, 2] = 1.3  # root height: standing, feet above the floor
        >>> ids = torch.arange(2)
        >>> physics.reset_envs(ids, qpos, torch.zeros(2, m.nv), torch.zeros(2, m.na), torch.zeros(2, m.nu))
        >>> failed = physics.step(torch.zeros(2, m.nu))
        >>> failed.tolist(), physics.qpos.dtype, bool(physics.qpos[0, 2] < 1.3)
        ([False, False], torch.float32, True)
    """

    name: ClassVar[str] = "warp"
    dtype: ClassVar[torch.dtype] = torch.float32

    def __init__(
        self,
        walker: WalkerModel,
        num_envs: int,
        *,
        device="cpu",
        n_substeps: int = 6,
        nthread: int = 2,
        nconmax: int = NCONMAX,
        njmax: int = NJMAX,
        physics_profile: str = "dm_control",
        deterministic: bool = True,
        graph: bool | None = None,
    ):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if int(n_substeps) < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
        if int(nconmax) < 1 or int(njmax) < 1:
            raise ValueError(f"nconmax and njmax must be >= 1, got nconmax={nconmax}, njmax={njmax}")
        torch_device, self._wp_device = warp_device(device)
        super().__init__(walker, num_envs, device=torch_device, n_substeps=n_substeps, nthread=nthread,
                         physics_profile=physics_profile)
        self.nconmax, self.njmax = int(nconmax), int(njmax)
        walker = self.walker
        mjm = walker.model
        self._root_qadr, self._root_dadr = int(walker.root_qposadr[0]), int(walker.root_dofadr[0])
        self._root_body, self._dt = int(walker.root_body_id), float(mjm.opt.timestep)
        n = self.num_envs
        is_cuda = wp.get_device(self._wp_device).is_cuda
        self._use_graph = is_cuda and wp.is_mempool_enabled(self._wp_device) if graph is None else bool(graph)
        if is_cuda and not self._use_graph:
            logger.warning("warp's memory pool is off on %s: the control step runs without a CUDA graph (slower)", self._wp_device)
        with wp.ScopedDevice(self._wp_device):
            self._m = mjw.put_model(mjm)
            self._m.opt.warn_overflow = 0  # _check_worlds counts overflows; a printf per world in a graph helps no one
            self._m.opt.deterministic = int(mjw.DeterminismType.ALL if deterministic else mjw.DeterminismType.NONE)
            self._m.opt.graph_conditional = solver_graph_conditional(
                is_cuda, self._use_graph, is_cuda and wp.is_conditional_graph_supported())
            self._d = mjw.put_data(mjm, mujoco.MjData(mjm), nworld=n, nconmax=self.nconmax, njmax=self.njmax)
            zeros = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype)  # noqa: E731
            self._saved = [zeros(n, mjm.nq), zeros(n, mjm.nv), zeros(n, mjm.na), zeros(n, mjm.nu)]
            self._failed = zeros(n, dtype=wp.bool)
            self._overflow_count = zeros(2, dtype=wp.int64)
            self._overflow_kinds = zeros(1, dtype=int)
            self._targets = (zeros(self.n_substeps + 1, n, 3), zeros(self.n_substeps + 1, n, 4))
            self._gains = zeros(4)  # the root assist's scaled gains, read by the graph
            # a reset's inputs, at fixed addresses so that a recorded graph reads this call's values
            self._reset_mask = zeros(n, dtype=wp.bool)
            self._reset_rows = [zeros(n, mjm.nq), zeros(n, mjm.nv), zeros(n, mjm.na), zeros(n, mjm.nu)]
        d = self._d
        view = wp.to_torch
        self.qpos, self.qvel, self.act, self.ctrl = view(d.qpos), view(d.qvel), view(d.act), view(d.ctrl)
        self.qacc_warmstart, self.xfrc_applied = view(d.qacc_warmstart), view(d.xfrc_applied)
        self.xpos, self.xquat = view(d.xpos), view(d.xquat)
        self.xmat = view(d.xmat).view(n, mjm.nbody, 9)  # row-major, as MuJoCo C stores it
        self.subtree_com, self.actuator_force = view(d.subtree_com), view(d.actuator_force)
        self.overflow_count = view(self._overflow_count)
        self._overflow_kinds_view = view(self._overflow_kinds)
        self._target_pos, self._target_quat = view(self._targets[0]), view(self._targets[1])
        self._assist_gains = view(self._gains)
        self._reset_mask_view = view(self._reset_mask)
        self._reset_views = [view(x) for x in self._reset_rows]
        self._graphs: dict[str, object] = {}  # "free", "fixed", "assist" (control steps), "reset", "forward"
        self._streams: dict[int, object] = {}  # torch stream handle -> its warp Stream, made once
        self._overflows_read = (0, 0)  # overflow_count at the last new_overflows()

    # ------------------------------------------------------------------ contract
    def reset_envs(self, ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor, act: torch.Tensor, ctrl: torch.Tensor) -> None:
        """Write the state of worlds ``ids`` (warmstart, time and overflow flags cleared), then their kinematics.

        The rows are scattered into the reset buffers on the device and reset by mask (:meth:`reset_masked`'s
        recorded graph); forward position and velocity stages run for every world: for the others they
        recompute the same values from an unchanged state.
        """
        m = self.walker.model
        ids = torch.as_tensor(ids, device=self.device).reshape(-1)
        if ids.dtype != torch.int64:
            raise ValueError(f"ids must be a LongTensor of env indices, got dtype {ids.dtype}")
        rows = ids.numel()
        inputs = []
        for name, x, dim in (("qpos", qpos, m.nq), ("qvel", qvel, m.nv), ("act", act, m.na), ("ctrl", ctrl, m.nu)):
            x = torch.as_tensor(x)
            if x.shape != (rows, dim):
                raise ValueError(f"{name} must have shape [{rows}, {dim}] (one row per id), got {tuple(x.shape)}")
            inputs.append(x)
        if rows == 0:
            return
        with self._on_torch_stream():
            self._reset_mask_view.zero_()
            self._reset_mask_view[ids] = True
            for buffer, x in zip(self._reset_views, inputs):
                buffer[ids] = x.to(self.device, torch.float32)
        self._run("reset", self._reset_kernels)

    def reset_masked(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor, act: torch.Tensor,
                     ctrl: torch.Tensor) -> None:
        """:meth:`reset_envs` of the worlds where ``mask`` ([N] bool) is True, from full ``[N, ...]`` rows.

        One kernel over every world (a world outside the mask keeps its state) and the forward stages,
        one graph launch on a GPU: nothing is read back to the host, so a partial reset costs no device
        synchronisation.
        """
        m, n = self.walker.model, self.num_envs
        mask = torch.as_tensor(mask, device=self.device).reshape(-1)
        if mask.shape != (n,) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape [{n}], got {tuple(mask.shape)} {mask.dtype}")
        inputs = []
        for name, x, dim in (("qpos", qpos, m.nq), ("qvel", qvel, m.nv), ("act", act, m.na), ("ctrl", ctrl, m.nu)):
            x = torch.as_tensor(x)
            if x.shape != (n, dim):
                raise ValueError(f"{name} must have shape [{n}, {dim}] (one row per world), got {tuple(x.shape)}")
            inputs.append(x)
        with self._on_torch_stream():
            self._reset_mask_view.copy_(mask)
            for buffer, x in zip(self._reset_views, inputs):
                buffer.copy_(x)
        self._run("reset", self._reset_kernels)

    def step(self, ctrl: torch.Tensor, root_targets: tuple[torch.Tensor, torch.Tensor] | None = None,
             root_assist: torch.Tensor | None = None) -> torch.Tensor:
        """One control step with ``ctrl [N, nu]`` held; fixed base when ``root_targets=(pos [S+1, N, 3], quat [S+1, N, 4])``,
        the assisted free base when ``root_assist`` (``[4]`` scaled gains on the device) comes with them.

        Returns the bool ``[N]`` mask of worlds that failed this step (their state is the one before it).
        """
        n, nu, s = self.num_envs, self.walker.model.nu, self.n_substeps
        if tuple(ctrl.shape) != (n, nu):
            raise ValueError(f"ctrl must have shape [{n}, {nu}], got {tuple(ctrl.shape)}")
        if root_assist is not None and (root_targets is None or tuple(root_assist.shape) != (4,)):
            raise ValueError("root_assist must be the [4] gains (kp, kd, kp_rot, kd_rot) and needs root_targets, "
                             f"got {tuple(root_assist.shape)} with root_targets={'none' if root_targets is None else 'given'}")
        if root_targets is not None:
            pos, quat = root_targets
            if tuple(pos.shape) != (s + 1, n, 3) or tuple(quat.shape) != (s + 1, n, 4):
                raise ValueError(
                    f"root_targets must be (pos [{s + 1}, {n}, 3], quat [{s + 1}, {n}, 4]), "
                    f"got {tuple(pos.shape)} and {tuple(quat.shape)}"
                )
        mode = "free" if root_targets is None else "fixed" if root_assist is None else "assist"
        with self._on_torch_stream():
            self.ctrl.copy_(ctrl)
            if root_assist is not None:
                self._assist_gains.copy_(root_assist)
            if root_targets is not None:
                self._target_pos.copy_(root_targets[0])
                self._target_quat.copy_(root_targets[1])
        self._run(mode, lambda: self._control_step(mode))
        return wp.to_torch(self._failed).clone()

    def _forward_all(self) -> None:
        self._run("forward", self._forward)

    def close(self) -> None:
        """Wait for the device's queued work (a graph may still be running), then release the graphs and warp arrays."""
        if self._d is not None:
            wp.synchronize_device(self._wp_device)
        self._graphs.clear()
        self._streams.clear()
        self._m = self._d = None

    # ------------------------------------------------------------------ reporting
    def new_overflows(self, counts: list[int]) -> int:
        """World-steps terminated on a world's own overflow since the last call, from ``overflow_count.tolist()``.

        Raises :class:`ContactPoolOverflow` (naming what to raise) where the shared contact pool overflowed
        since the last call; logs :meth:`overflow_report` as a warning where a world's buffers did.
        """
        (world_steps, pooled), (world_read, pool_read) = counts, self._overflows_read
        self._overflows_read = (world_steps, pooled)
        new = world_steps - world_read
        if pooled > pool_read:
            raise ContactPoolOverflow(self.overflow_report())
        if new:
            logger.warning("%s", self.overflow_report())
        return new

    def overflow_report(self) -> str | None:
        """``None`` if no buffer ever overflowed, else a message naming the kinds and what to raise (reads the device)."""
        with self._on_torch_stream():
            world_steps, pooled, kinds = torch.cat([self.overflow_count, self._overflow_kinds_view.long()]).tolist()
        if world_steps == 0 and pooled == 0:
            return None
        names = [f.name for f in mjw.OverflowType if f.value and not f.value & (f.value - 1) and kinds & f.value]
        fixes = sorted({_OVERFLOW_FIX.get(k, "nconmax") for k in names})
        what = []
        if world_steps:
            what.append(f"{world_steps} world-step(s) overflowed their own buffers (those envs were terminated)")
        if pooled:
            what.append(f"on {pooled} step(s) the contact pool shared by all {self.num_envs} worlds overflowed "
                        "(every env was terminated: which lost contacts is unknown)")
        return (
            f"MuJoCo Warp buffer overflow ({', '.join(names)}): {'; '.join(what)}; raise {' and '.join(fixes)} "
            f"(now nconmax={self.nconmax}, njmax={self.njmax}): env.kwargs={{physics_kwargs: {{{fixes[0]}: "
            f"{2 * (self.nconmax if fixes[0] == 'nconmax' else self.njmax)}}}}}"
        )

    # ------------------------------------------------------------------ kernels
    def _reset_kernels(self) -> None:
        d = self._d
        wp.launch(
            _reset_masked_worlds, dim=self.num_envs, inputs=[self._reset_mask, *self._reset_rows],
            outputs=[d.qpos, d.qvel, d.act, d.ctrl, d.qacc_warmstart, d.qacc, d.act_dot, d.qfrc_applied,
                     d.time, d.overflow, self._failed],
        )
        self._forward()

    def _forward(self) -> None:
        mjw.fwd_position(self._m, self._d)
        mjw.fwd_velocity(self._m, self._d)

    def _control_step(self, mode: str) -> None:
        m, d = self._m, self._d
        n = self.num_envs
        wp.launch(_save_state, dim=n, inputs=[d.qpos, d.qvel, d.act, d.actuator_force],
                  outputs=[d.overflow, *self._saved])
        for k in range(self.n_substeps + 1):
            if mode == "fixed":
                wp.launch(_hold_root, dim=n, inputs=[k, self._root_qadr, self._root_dadr, *self._targets],
                          outputs=[d.qpos, d.qvel])
            if mode == "assist" and k < self.n_substeps:
                wp.launch(_assist_root, dim=n, inputs=[k, self._root_qadr, self._root_dadr, self._root_body, self._dt,
                                                       *self._targets, self._gains, d.qpos, d.qvel],
                          outputs=[d.xfrc_applied])
            if k < self.n_substeps:
                mjw.step(m, d)
        if mode == "assist":
            wp.launch(_clear_root_wrench, dim=n, inputs=[self._root_body], outputs=[d.xfrc_applied])
        wp.launch(
            _check_worlds, dim=n, inputs=[WORLD_OVERFLOWS, POOL_OVERFLOWS, d.overflow, *self._saved],
            outputs=[d.qpos, d.qvel, d.act, d.actuator_force, d.qacc_warmstart, self._failed,
                     self._overflow_count, self._overflow_kinds],
        )
        mjw.kinematics(m, d)
        mjw.com_pos(m, d)

    def _run(self, key: str, launch) -> None:
        # ``launch`` queues kernels; with graphs they are recorded once per key and replayed after.
        if self._use_graph and key not in self._graphs:
            self._graphs[key] = self._capture(launch)  # records, runs nothing
        with self._on_torch_stream():
            if self._use_graph:
                wp.capture_launch(self._graphs[key])
            else:
                launch()

    def _on_torch_stream(self):
        # Warp work is queued on torch's current stream: ordered with the task's torch ops and safe
        # for torch's caching allocator, with no host synchronisation; one warp Stream per torch stream.
        if self.device.type == "cpu":
            return wp.ScopedDevice("cpu")
        torch_stream = torch.cuda.current_stream(self.device)
        stream = self._streams.get(torch_stream.cuda_stream)
        if stream is None:
            stream = self._streams[torch_stream.cuda_stream] = wp.stream_from_torch(torch_stream)
        return wp.ScopedStream(stream)

    def _capture(self, launch):
        # A CUDA graph cannot be captured on torch's legacy default stream: capture on warp's own stream
        # once (after torch's queued work), then launch it on torch's stream. The garbage collector is
        # paused: a stale graph finalised during the capture would record its destructor into the new one.
        if self.device.type == "cuda":
            torch.cuda.current_stream(self.device).synchronize()
        enabled = gc.isenabled()
        gc.disable()
        try:
            with wp.ScopedDevice(self._wp_device), wp.ScopedCapture(self._wp_device) as capture:
                launch()
        finally:
            if enabled:
                gc.enable()
        return capture.graph

    def __repr__(self) -> str:
        return (f"WarpPhysics(num_envs={self.num_envs}, device={str(self.device)!r}, n_substeps={self.n_substeps}, "
                f"nconmax={self.nconmax}, njmax={self.njmax}, physics_profile={self.physics_profile!r})")
