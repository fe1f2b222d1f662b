"""Env throughput on any physics backend and device, on the trainer's collection path: the part of
``bench_env.py`` behind ``--backend`` / ``--device``, and the env step of ``gpu_check.sh``.

    python benchmarks/env_backend.py --backend warp --device cuda --num-envs 1024 4096 8192 --json OUT.json
    python benchmarks/env_backend.py --backend warp --device cuda --warm-only --json WARM.json

For each ``num_envs``: the task (:class:`~torchrl_mmppo.envs.mimic_task.MimicTask`) on that backend
resets at random starts, warms up (on a GPU this includes the CUDA graph capture; ``--warm-only``
compiles warp's kernels into its cache before anything is timed), then runs timed rounds of control
steps with reference-holding actions plus noise, so episodes end and restart as in training.

The step is the one the trainer's collector runs (``torchrl_mmppo.training.collector``): where the
task is ``sync_free`` (every device but the CPU) the automatic reset is ``task.reset(done)`` on every
step, by mask, with no ``done.any()`` read (what ``MaskedAutoResetEnv`` does); on the CPU, TorchRL's
``if done.any(): reset`` (a read costs nothing there). After the timed rounds a few more steps run
under :class:`~torchrl_mmppo.envs.host_sync.HostSyncRecorder`: ``host_syncs_per_step`` is what it
counted per step (target on a GPU: 0). Each round also times the bare physics (``physics.step``
with the same controls) so the task's share of a step is measured: ``task_fraction = 1 - physics_s /
env_s``. On CUDA every timed region ends with a ``torch.cuda.synchronize``; nothing inside it waits
for the host.

Reported per size: env steps/s (all envs), physics steps/s (env steps x substeps), the task fraction,
the episodes that ended in the timed rounds, the host syncs per step, and the warp backend's
buffer-overflow report (``None``: no overflow). With ``--json`` the file is rewritten after every
size, so a run stopped by a timeout keeps the sizes it finished.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

__all__ = ["bench_backend", "format_backend_result", "warm_kernels"]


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


def _collector_step(task, n: int, noise: float, generator: torch.Generator) -> Callable[[], torch.Tensor]:
    """One control step as the trainer's collector drives the env; returns the ``done`` mask (on the device)."""
    dev = task.device

    def step() -> torch.Tensor:
        a = task.reference_action() + noise * torch.randn(n, 56, generator=generator, device=dev, dtype=task.dtype)
        _, _, terminated, truncated, _ = task.step(a.clamp(-1, 1))
        done = terminated | truncated
        if task.sync_free:  # MaskedAutoResetEnv: reset by mask every step, nothing read back
            task.reset(done)
        elif bool(done.any()):  # TorchRL's any_done / maybe_reset, the CPU path
            task.reset(done)
        return done

    return step


def _host_syncs_per_step(step: Callable[[], torch.Tensor], steps: int) -> tuple[float, list[str]]:
    from torchrl_mmppo.envs.host_sync import HostSyncRecorder

    with HostSyncRecorder() as rec:
        for _ in range(steps):
            step()
    return len(rec.calls) / steps, sorted({f"{op} at {where}" for op, where in rec.calls})


def bench_backend(backend: str, device: str, num_envs: list[int], *, steps: int = 50, warmup: int = 5,
                  rounds: int = 3, nthread: int = 2, seed: int = 0, noise: float = 0.1, sync_steps: int = 3,
                  sync_free: bool | None = None, task_kwargs: dict | None = None,
                  on_size: Callable[[dict], None] | None = None) -> dict:
    """Time the task and the bare physics on ``backend`` / ``device`` for each size; return the JSON payload part.

    ``task_kwargs`` go to :class:`~torchrl_mmppo.envs.mimic_task.MimicTask`; ``sync_free`` overrides
    the task's (``None``: its default, True on every device but the CPU; tests set it on the CPU);
    ``on_size(payload)`` is called after every size with the payload so far (the CLI writes its JSON there).

    Example:
        >>> out = bench_backend("mujoco", "cpu", [2], steps=2, warmup=1, rounds=1, nthread=1)
        >>> sorted(out["sizes"]["2"])[:3], out["backend"]
        (['build_and_warmup_s', 'env_round_s', 'env_steps_per_s'], 'mujoco')
    """
    from torchrl_mmppo.envs.mimic_task import MimicTask

    if steps < 1 or rounds < 1 or warmup < 0 or sync_steps < 1:
        raise ValueError(f"need steps >= 1, rounds >= 1, warmup >= 0, sync_steps >= 1; "
                         f"got {steps}, {rounds}, {warmup}, {sync_steps}")
    sizes = {}
    payload = {"backend": backend, "device": str(torch.device(device)), "steps_per_round": steps, "rounds": rounds,
               "warmup_steps": warmup, "task_kwargs": dict(task_kwargs or {}), "sizes": sizes}
    for n in num_envs:
        build = time.perf_counter()
        task = MimicTask(num_envs=n, nthread=nthread, seed=seed, backend=backend, device=device, **(task_kwargs or {}))
        if sync_free is not None:
            task.sync_free = sync_free
        task.reset()
        dev = task.device
        step = _collector_step(task, n, noise, torch.Generator(device=dev).manual_seed(seed))
        ended = torch.zeros((), dtype=torch.long, device=dev)

        def env_step():
            nonlocal ended
            ended = ended + step().sum()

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
        episodes = int(ended)
        syncs, sync_calls = _host_syncs_per_step(step, sync_steps)
        env_best, physics_best = min(env_s), min(physics_s)
        report = getattr(task.physics, "overflow_report", lambda: None)()
        sizes[str(n)] = {
            "env_steps_per_s": n * steps / env_best,
            "physics_steps_per_s": n * steps * task.n_substeps / physics_best,
            "task_fraction": max(0.0, 1.0 - physics_best / env_best),
            "env_round_s": env_s,
            "physics_round_s": physics_s,
            "build_and_warmup_s": build_s,
            "episodes_ended": episodes,
            "sync_free": bool(task.sync_free),
            "host_syncs_per_step": syncs,
            "host_sync_calls": sync_calls,
            "overflow_report": report,
        }
        task.close()
        if on_size is not None:
            on_size(payload)
    return payload


def warm_kernels(backend: str, device: str, num_envs: int = 64, steps: int = 3) -> dict:
    """Build the task in each base mode (free, fixed, assisted) and step it, masked resets included, so every
    kernel the env benchmark and the trainer launch is compiled and cached (warp: ``~/.cache/warp``) before
    anything is timed; returns the seconds each mode took (the first holds the compile)."""
    from torchrl_mmppo.envs.mimic_task import MimicTask

    modes = {"free_base": {}, "fixed_base": {"fixed_base": True}, "assisted_base": {"root_assist_scale": 0.5}}
    seconds = {}
    for name, kwargs in modes.items():
        start = time.perf_counter()
        task = MimicTask(num_envs=num_envs, seed=0, backend=backend, device=device, **kwargs)
        task.reset()
        step = _collector_step(task, num_envs, 0.1, torch.Generator(device=task.device).manual_seed(0))
        for _ in range(steps):
            step()
        task.physics.step(task.physics.ctrl.clone())
        _sync(task.device)
        task.close()
        seconds[name] = time.perf_counter() - start
    return {"backend": backend, "device": str(torch.device(device)), "num_envs": num_envs, "steps": steps,
            "seconds": seconds}


def format_backend_result(result: dict, host_syncs: bool = False) -> list[list]:
    """Table rows ``[num_envs, env steps/s, physics steps/s, task share, episodes ended]`` of :func:`bench_backend`
    (``host_syncs``: plus the host syncs per step)."""
    return [[n, s["env_steps_per_s"], s["physics_steps_per_s"], f"{100 * s['task_fraction']:.1f}%", s["episodes_ended"],
             *([s["host_syncs_per_step"]] if host_syncs else [])] for n, s in result["sizes"].items()]


HEADER = ["num_envs", "env steps/s", "physics steps/s", "task share", "episodes ended", "host syncs/step"]


def main(argv=None) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.common import format_table, machine_info, report, write_json

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", default="warp")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 8192])
    parser.add_argument("--steps", type=int, default=50, help="control steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps per size")
    parser.add_argument("--threads", type=int, default=2, help="physics threads of a CPU backend")
    parser.add_argument("--warm-only", action="store_true", help="compile and cache the kernels (64 envs, each base "
                        "mode), time nothing else")
    parser.add_argument("--task-kwarg", action="append", default=[], metavar="KEY=VALUE",
                        help="a MimicTask argument (VALUE read as JSON, else a string), e.g. fixed_base=true")
    parser.add_argument("--json", default=None, help="write the results here (after every size)")
    args = parser.parse_args(argv)
    task_kwargs = {}
    for item in args.task_kwarg:
        key, sep, value = item.partition("=")
        if not sep or not key:
            parser.error(f"--task-kwarg {item!r}: expected KEY=VALUE")
        try:
            task_kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            task_kwargs[key] = value
    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: torch {torch.__version__} sees no CUDA GPU")
    if args.warm_only:
        result = warm_kernels(args.backend, args.device)
        result["machine"] = machine_info()
        print(format_table(["base", "build + steps (s)"], [[k, v] for k, v in result["seconds"].items()]))
        return report(result, args.json)

    machine = machine_info()

    def on_size(payload: dict) -> None:
        if args.json:
            write_json(args.json, {**payload, "machine": machine})

    result = bench_backend(args.backend, args.device, args.num_envs, steps=args.steps, warmup=args.warmup,
                           rounds=args.rounds, nthread=args.threads, task_kwargs=task_kwargs, on_size=on_size)
    print(format_table(HEADER, format_backend_result(result, host_syncs=True)))
    result["machine"] = machine
    print(f"\n{result['backend']} on {result['device']}: {machine.get('gpu') or machine['cpu']}")
    return report(result, args.json)


if __name__ == "__main__":
    main()
