"""Env throughput on any physics backend and device: the part of ``bench_env.py`` behind ``--backend`` / ``--device``.

For each ``num_envs``: the task (:class:`~torchrl_mmppo.envs.mimic_task.MimicTask`) on that backend
resets at random starts, warms up (on a GPU this includes warp's kernel compile and the CUDA graph
capture), then runs timed rounds of control steps with reference-holding actions plus noise
(episodes end and restart as in training: a partial reset where any ended, as the TorchRL env does). Each round also times the bare
physics (``physics.step`` with the same controls) so the task's share of a step is measured rather
than assumed: ``task_fraction = 1 - physics_s / env_s``. On CUDA every timed region ends with a
``torch.cuda.synchronize``; nothing inside it waits for the host.

Reported per size: env steps/s (all envs), physics steps/s (env steps x substeps), the task fraction,
the episodes that ended in the timed rounds, and the warp backend's buffer-overflow report (``None``:
no overflow).
"""
from __future__ import annotations

import time

import torch

__all__ = ["bench_backend", "format_backend_result"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, steps: int, device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync(device)
    return time.perf_counter() - start


def bench_backend(backend: str, device: str, num_envs: list[int], *, steps: int = 50, warmup: int = 5,
                  rounds: int = 3, nthread: int = 2, seed: int = 0, noise: float = 0.1) -> dict:
    """Time the task and the bare physics on ``backend`` / ``device`` for each size; return the JSON payload part.

    Example:
        >>> out = bench_backend("mujoco", "cpu", [2], steps=2, warmup=1, rounds=1, nthread=1)
        >>> sorted(out["sizes"]["2"])[:3], out["backend"]
        (['build_and_warmup_s', 'env_round_s', 'env_steps_per_s'], 'mujoco')
    """
    from torchrl_mmppo.envs.mimic_task import MimicTask

    if steps < 1 or rounds < 1 or warmup < 0:
        raise ValueError(f"need steps >= 1, rounds >= 1, warmup >= 0; got {steps}, {rounds}, {warmup}")
    sizes = {}
    for n in num_envs:
        build = time.perf_counter()
        task = MimicTask(num_envs=n, nthread=nthread, seed=seed, backend=backend, device=device)
        task.reset()
        dev = task.device
        g = torch.Generator(device=dev).manual_seed(seed)
        ended = torch.zeros((), dtype=torch.long, device=dev)

        def env_step():
            nonlocal ended
            a = task.reference_action() + noise * torch.randn(n, 56, generator=g, device=dev, dtype=task.dtype)
            _, _, terminated, truncated, _ = task.step(a.clamp(-1, 1))
            done = terminated | truncated
            if bool(done.any()):  # as HumanoidMimicEnv does: a reset only where an episode ended
                task.reset(done)
            ended = ended + done.sum()

        ctrl = task.physics.ctrl.clone()

        def physics_step():
            task.physics.step(ctrl)

        for _ in range(warmup):
            env_step()
            physics_step()
        _sync(dev)
        ended.zero_()
        build_s = time.perf_counter() - build
        env_s, physics_s = [], []
        for _ in range(rounds):
            env_s.append(_timed(env_step, steps, dev))
            state = task.physics.state_dict()
            physics_s.append(_timed(physics_step, steps, dev))
            task.physics.load_state_dict(state)
        env_best, physics_best = min(env_s), min(physics_s)
        report = getattr(task.physics, "overflow_report", lambda: None)()
        sizes[str(n)] = {
            "env_steps_per_s": n * steps / env_best,
            "physics_steps_per_s": n * steps * task.n_substeps / physics_best,
            "task_fraction": max(0.0, 1.0 - physics_best / env_best),
            "env_round_s": env_s,
            "physics_round_s": physics_s,
            "build_and_warmup_s": build_s,
            "episodes_ended": int(ended),
            "overflow_report": report,
        }
        task.close()
    return {"backend": backend, "device": str(torch.device(device)), "steps_per_round": steps, "rounds": rounds,
            "warmup_steps": warmup, "sizes": sizes}


def format_backend_result(result: dict) -> list[list]:
    """Table rows ``[num_envs, env steps/s, physics steps/s, task share, episodes ended]`` of :func:`bench_backend`."""
    return [[n, s["env_steps_per_s"], s["physics_steps_per_s"], f"{100 * s['task_fraction']:.1f}%", s["episodes_ended"]]
            for n, s in result["sizes"].items()]
