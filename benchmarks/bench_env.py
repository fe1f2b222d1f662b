"""Environment throughput: HumanoidMimicEnv against the physics ceiling and dm_control's tracking task.

    python benchmarks/bench_env.py [--json PATH] [--quick] [--num-envs 16 64 256] [--threads 2]
    python benchmarks/bench_env.py --profiles dm_control fast fast_noself [--json PATH]

For each ``num_envs`` it measures, in the same process and interleaved round by round (so that a
shared, noisy CPU affects every variant alike; the best round of each is reported):

* ``env``: :class:`~torchrl_mmppo.envs.HumanoidMimicEnv` steps/s through TorchRL
  (``step_and_maybe_reset``, as a collector drives it), with a policy that holds the next reference
  pose plus noise, so episodes end and partial resets happen as in training;
* ``task``: the same on :class:`~torchrl_mmppo.envs.mimic_task.MimicTask` (the torch task on the
  ``"mujoco"`` backend, no TorchRL), timing its physics calls apart: ``task_share`` is the fraction of
  a task step spent outside the backend's ``step`` and ``reset_envs`` (the torch task: observations,
  reward, termination, reset bookkeeping);
* the physics ceiling: the same model, the same starting states and the same actions, 6 substeps per
  step with the control held and nothing else, stepped by ``mujoco.rollout`` (a persistent
  ``Rollout`` with ``threads`` threads) and by ``mujoco.batch.Batch``; the faster is the ceiling;
* ``ratio`` = env / ceiling (target: >= 0.8 at 256 envs).

With ``--profiles``, instead: env steps/s (``step_and_maybe_reset``, the same policy) of one env per
physics profile (``torchrl_mmppo/envs/physics/profiles.py``) at each ``num_envs``, the profiles'
rounds interleaved, and each profile's ratio to ``"dm_control"`` measured in the same run; beside it
the physics alone under each profile (``mujoco.batch`` from the round's start states with its actions,
no resets) and its ratio, so the table shows how much of a profile's physics speed-up the env keeps.

Either way the JSON is written after every ``num_envs`` (a run cut short keeps the sizes it finished).

Then dm_control's own ``MultiClipMocapTracking`` (comic reward, ``ref_steps`` 1..5, the V2020 walker,
one environment: dm_control has no batching) on the same clips, whose HDF5 file is written from the
library in dm_control's trajectory format (:func:`write_dm_control_hdf5`) into a temporary folder.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import format_table, machine_info, report, set_threads, write_json  # noqa: E402


def write_dm_control_hdf5(library, path, clip_ids=None) -> list[str]:
    """Write clips of a MotionLibrary as dm_control mocap trajectories (``HDF5TrajectoryLoader``'s format).

    Per clip: a group named by the clip id with attributes ``dt`` and ``num_steps``, a ``walkers/walker_0``
    group holding one ``[dim, T]`` float64 dataset per ``WalkerPose`` field (position, quaternion,
    joints, ..., body_quaternions) plus empty ``scaling`` / ``markers`` groups, and an empty ``props``
    group. Returns the clip ids written.
    """
    import h5py
    from dm_control.locomotion.mocap import mocap_pb2

    clip_ids = list(library.clip_ids if clip_ids is None else clip_ids)
    pose_fields = [f.name for f in mocap_pb2.WalkerPose.DESCRIPTOR.fields]
    missing = sorted(set(pose_fields) - set(library.fields))
    if missing:
        raise ValueError(f"the library lacks dm_control WalkerPose fields {missing}")
    with h5py.File(path, "w") as f:
        for clip_id in clip_ids:
            c = library.clip_index(clip_id)
            start, length = int(library.starts[c]), int(library.lengths[c])
            group = f.create_group(clip_id)
            group.attrs["dt"] = float(library.dt)
            group.attrs["num_steps"] = length
            walker = group.create_group("walkers").create_group("walker_0")
            walker.create_group("scaling")
            walker.create_group("markers")
            for name in pose_fields:
                values = library.fields[name][start:start + length].cpu().numpy().astype(np.float64)
                walker.create_dataset(name, data=values.T)
            group.create_group("props")
    return clip_ids


def _hold_actions(task, rng, noise):
    """Actions holding each env's next reference pose, plus Gaussian noise (clipped to [-1, 1]), float32 numpy."""
    action = task.reference_action().numpy()
    return np.clip(action + noise * rng.standard_normal(action.shape), -1.0, 1.0).astype(np.float32)


class _TimedPhysics:
    """Adds up the seconds a task spends in its backend's ``step`` and ``reset_envs`` (MuJoCo's work)."""

    def __init__(self, physics):
        self.physics, self.seconds = physics, 0.0

    def _timed(self, method):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            out = method(*args, **kwargs)
            self.seconds += time.perf_counter() - t0
            return out

        return call

    def __enter__(self):
        p = self.physics
        p.step, p.reset_envs = self._timed(p.step), self._timed(p.reset_envs)
        self.seconds = 0.0
        return self

    def __exit__(self, *exc):
        del self.physics.step, self.physics.reset_envs  # back to the backend's own methods


class _Ceiling:
    """The physics alone: the env's model stepped ``n_substeps`` times per action by rollout and by batch."""

    def __init__(self, task, threads):
        import mujoco
        from mujoco import batch as mjbatch
        from mujoco import rollout as mjrollout

        self.mujoco = mujoco
        self.model = task.physics.walker.model  # the model the backend steps (its profile, sensors off)
        self.n, self.substeps = task.num_envs, task.n_substeps
        self.actuator_ids = task.walker.actuator_ids
        self.batch = mjbatch.Batch(self.model, self.n, nthread=threads)
        self.batch_ctrl = self.batch.bind("ctrl")
        self.rollout = mjrollout.Rollout(nthread=threads)
        self.datas = [mujoco.MjData(self.model) for _ in range(max(1, threads))]
        self.models = [self.model] * self.n
        self.full = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        nstate = mujoco.mj_stateSize(self.model, self.full)
        self.state0 = np.zeros((self.n, nstate))
        self.out = np.zeros((self.n, self.substeps, nstate))
        self.sensor = np.zeros((self.n, self.substeps, self.model.nsensordata))
        self.control = np.zeros((self.n, self.substeps, self.model.nu))
        self._scratch = mujoco.MjData(self.model)

    def load(self, integration_states):
        """Start both steppers from the env's states (its Batch rows, mjSTATE_INTEGRATION)."""
        mj = self.mujoco
        self.batch.state[:] = integration_states
        spec = mj.mjtState.mjSTATE_INTEGRATION.value
        for i in range(self.n):
            mj.mj_setState(self.model, self._scratch, integration_states[i], spec)
            mj.mj_getState(self.model, self._scratch, self.state0[i], self.full)

    def run_batch(self, actions):
        for a in actions:
            self.batch_ctrl[:, self.actuator_ids] = a
            self.batch.step(nstep=self.substeps)

    def run_rollout(self, actions):
        for a in actions:
            self.control[:, :, self.actuator_ids] = a[:, None, :]
            self.rollout.rollout(self.models, self.datas, self.state0, self.control, nstep=self.substeps,
                                 state=self.out, sensordata=self.sensor, skip_checks=True)
            self.state0[:] = self.out[:, -1]

    def close(self):
        self.rollout.close()


def bench_ours(num_envs, steps, rounds, threads, noise=0.1):
    import torch

    from torchrl_mmppo.envs import HumanoidMimicEnv

    env = HumanoidMimicEnv(num_envs=num_envs, nthread=threads, seed=0)
    task = env.task
    ceiling = _Ceiling(task, threads)
    timed = _TimedPhysics(task.physics)
    rng = np.random.default_rng(0)
    td = env.reset()
    best = {"env": 0.0, "task": 0.0, "rollout": 0.0, "batch": 0.0}
    best_share = None
    episodes_done = 0
    for round_index in range(rounds + 1):  # round 0 warms up and is not counted
        start_states = np.array(task.physics._batch.state)
        actions = []
        t0 = time.perf_counter()
        for _step in range(steps):
            a = _hold_actions(task, rng, noise)
            actions.append(a)
            td["action"] = torch.from_numpy(a)
            out, td = env.step_and_maybe_reset(td)
            episodes_done += int(out["next", "done"].sum())
        t_env = time.perf_counter() - t0

        with timed:
            t0 = time.perf_counter()
            for a in actions:
                _, _, terminated, truncated, _ = task.step(torch.from_numpy(a))
                done = terminated | truncated
                if done.any():
                    task.reset(done)
            t_task = time.perf_counter() - t0
        share = 1.0 - timed.seconds / t_task

        ceiling.load(start_states)
        t0 = time.perf_counter()
        ceiling.run_batch(actions)
        t_batch = time.perf_counter() - t0
        t0 = time.perf_counter()
        ceiling.run_rollout(actions)
        t_rollout = time.perf_counter() - t0
        td = env.reset()  # the task ran on: restart the TorchRL loop from its state
        if round_index == 0:
            continue
        if best_share is None or num_envs * steps / t_task > best["task"]:
            best_share = share
        for name, t in (("env", t_env), ("task", t_task), ("batch", t_batch), ("rollout", t_rollout)):
            best[name] = max(best[name], num_envs * steps / t)
    ceiling.close()
    env.close()
    rates = {f"{k}_steps_per_s": v for k, v in best.items()}
    rates["ceiling_steps_per_s"] = max(best["batch"], best["rollout"])
    rates["ceiling_method"] = "mujoco.batch" if best["batch"] >= best["rollout"] else "mujoco.rollout"
    rates["ratio"] = best["env"] / rates["ceiling_steps_per_s"]
    rates["task_ratio"] = best["task"] / rates["ceiling_steps_per_s"]
    rates["task_share"] = best_share
    rates["episodes_ended"] = episodes_done
    return rates


def bench_profiles(num_envs, profiles, steps, rounds, threads, noise=0.1) -> dict:
    """Env steps/s of one HumanoidMimicEnv per physics profile at ``num_envs``, rounds interleaved (best round each)."""
    import torch

    from torchrl_mmppo.envs import HumanoidMimicEnv

    envs = {p: HumanoidMimicEnv(num_envs=num_envs, nthread=threads, seed=0, physics_profile=p) for p in profiles}
    ceilings = {p: _Ceiling(env.task, threads) for p, env in envs.items()}
    tds = {p: env.reset() for p, env in envs.items()}
    rngs = {p: np.random.default_rng(0) for p in profiles}
    best, physics = dict.fromkeys(profiles, 0.0), dict.fromkeys(profiles, 0.0)
    episodes = dict.fromkeys(profiles, 0)
    for round_index in range(rounds + 1):  # round 0 warms up and is not counted
        order = profiles if round_index % 2 == 0 else profiles[::-1]  # neither profile always runs first
        for p in order:
            env, td = envs[p], tds[p]
            start_states, actions = np.array(env.task.physics._batch.state), []
            t0 = time.perf_counter()
            for _step in range(steps):
                actions.append(_hold_actions(env.task, rngs[p], noise))
                td["action"] = torch.from_numpy(actions[-1])
                out, td = env.step_and_maybe_reset(td)
                episodes[p] += int(out["next", "done"].sum())
            elapsed = time.perf_counter() - t0
            tds[p] = td
            # the physics alone under this profile: the same start states and actions, no resets
            ceilings[p].load(start_states)
            t0 = time.perf_counter()
            ceilings[p].run_batch(actions)
            t_physics = time.perf_counter() - t0
            if round_index > 0:
                best[p] = max(best[p], num_envs * steps / elapsed)
                physics[p] = max(physics[p], num_envs * steps / t_physics)
    for p, env in envs.items():
        ceilings[p].close()
        env.close()
    return {p: {"env_steps_per_s": best[p], "ratio_to_dm_control": best[p] / best["dm_control"],
                "physics_steps_per_s": physics[p], "physics_ratio_to_dm_control": physics[p] / physics["dm_control"],
                "env_to_physics": best[p] / physics[p], "episodes_ended": episodes[p]} for p in profiles}


def _main_profiles(args) -> dict:
    """``--profiles``: env steps/s per physics profile and the ratio to ``"dm_control"``, JSON after every size."""
    profiles = list(dict.fromkeys(["dm_control", *args.profiles]))  # the reference of every ratio
    if args.quick:
        args.env_steps, args.rounds = 1024, 1
    set_threads(1)
    info = machine_info()
    info["load_average_before"] = list(os.getloadavg())
    payload = {
        "benchmark": "env_profiles",
        "machine": info,
        "settings": {"threads": args.threads, "env_steps_per_round": args.env_steps, "rounds": args.rounds,
                     "quick": args.quick, "profiles": profiles, "policy": "next reference pose + N(0, 0.1) noise",
                     "free_base": True},
        "results": [],
        "ratio": {},
        "target": {"fast_ratio_at_256": 1.3},
    }
    for n in args.num_envs:
        steps = max(8, args.env_steps // n)
        r = bench_profiles(n, profiles, steps, args.rounds, args.threads)
        payload["results"].append({"num_envs": n, "steps_per_round": steps, "profiles": r})
        payload["ratio"][str(n)] = {p: v["ratio_to_dm_control"] for p, v in r.items()}
        payload["machine"]["load_average_1_5_15"] = list(os.getloadavg())
        if args.json:
            write_json(args.json, payload)
    header = ["num_envs", *(f"{p} steps/s" for p in profiles), *(f"{p} / dm_control" for p in profiles[1:]),
              *(f"{p} physics / dm_control" for p in profiles[1:])]
    rows = [[r["num_envs"], *(r["profiles"][p]["env_steps_per_s"] for p in profiles),
             *(r["profiles"][p]["ratio_to_dm_control"] for p in profiles[1:]),
             *(r["profiles"][p]["physics_ratio_to_dm_control"] for p in profiles[1:])] for r in payload["results"]]
    text = format_table(header, rows) + (f"\nload average before/after: {info['load_average_before']} / "
                                         f"{payload['machine']['load_average_1_5_15']} on {info['cpu_count']} cores")
    return report(payload, args.json, text)


def bench_dm_control(clip_ids, seconds, noise=0.1):
    """Steps/s of dm_control's MultiClipMocapTracking on ``clip_ids`` (one env), or an explanation."""
    from dm_control import composer
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import tracking, types
    from dm_control.locomotion.walkers import cmu_humanoid

    from torchrl_mmppo.envs.motions import MotionLibrary

    library = MotionLibrary(clips=clip_ids)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "walk_tiny.h5")
        t0 = time.perf_counter()
        write_dm_control_hdf5(library, path)
        task = tracking.MultiClipMocapTracking(
            walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
            arena=floors.Floor(),
            ref_path=path,
            dataset=types.ClipCollection(ids=list(clip_ids)),
            ref_steps=(1, 2, 3, 4, 5),
            min_steps=10,
            reward_type="comic",
        )
        env = composer.Environment(task=task, random_state=np.random.RandomState(0),
                                   strip_singleton_obs_buffer_dim=True)
        env.reset()
        build_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        walker = task._walker

        def action():
            ref = task._clip_reference_features["joints"]
            target = ref[min(task._time_step + 1, len(ref) - 1)]
            a = walker.cmu_pose_to_actuation(target)
            return np.clip(a + noise * rng.standard_normal(a.shape), -1.0, 1.0)

        for _ in range(20):  # warm-up
            if env.step(action()).last():
                env.reset()
        steps, episodes = 0, 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            if env.step(action()).last():
                env.reset()
                episodes += 1
            steps += 1
        rate = steps / (time.perf_counter() - t0)
    return {"steps_per_s": rate, "steps": steps, "episodes_ended": episodes, "build_s": build_s,
            "num_clips": len(clip_ids)}


def _main_backend(parser, args) -> dict:
    """``--backend`` / ``--device``: the task and the bare physics on that backend (``benchmarks/env_backend.py``)."""
    import torch

    from benchmarks.env_backend import bench_backend, format_backend_result

    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: torch {torch.__version__} sees no CUDA GPU")
    rounds = 1 if args.quick else args.rounds
    result = bench_backend(args.backend, args.device, args.num_envs, steps=args.steps, rounds=rounds,
                           nthread=args.threads)
    header = ["num_envs", "env steps/s", "physics steps/s", "task share", "episodes ended"]
    print(format_table(header, format_backend_result(result)))
    result["machine"] = machine_info()
    print(f"\n{result['backend']} on {result['device']}: {result['machine'].get('gpu') or result['machine']['cpu']}")
    return report(result, args.json)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    parser.add_argument("--quick", action="store_true", help="fewer steps and rounds (a smoke run)")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[16, 64, 256])
    parser.add_argument("--threads", type=int, default=2, help="physics threads (mujoco thread pool)")
    parser.add_argument("--env-steps", type=int, default=4096, help="env steps (all envs) per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--dm-seconds", type=float, default=10.0)
    parser.add_argument("--backend", default="mujoco", help="physics backend; other than mujoco (or a GPU device): "
                        "env vs bare physics on it (benchmarks/env_backend.py)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (the warp backend)")
    parser.add_argument("--steps", type=int, default=50, help="control steps per round with --backend/--device")
    parser.add_argument("--profiles", nargs="+", default=None, help="physics profiles to compare (env steps/s and "
                        "the ratio to dm_control, which is always measured): e.g. dm_control fast fast_noself")
    args = parser.parse_args(argv)
    if args.profiles is not None:
        from torchrl_mmppo.envs.physics.profiles import PHYSICS_PROFILES

        unknown = [p for p in args.profiles if p not in PHYSICS_PROFILES]
        if unknown:
            parser.error(f"--profiles: unknown {unknown}; valid profiles: {sorted(PHYSICS_PROFILES)}")
        return _main_profiles(args)
    if args.backend != "mujoco" or args.device != "cpu":
        return _main_backend(parser, args)
    if args.quick:
        args.env_steps, args.rounds, args.dm_seconds = 1024, 1, 3.0
    set_threads(1)
    load_before = os.getloadavg()
    settings = {"threads": args.threads, "env_steps_per_round": args.env_steps, "rounds": args.rounds,
                "quick": args.quick, "physics_dt": 0.005, "control_dt": 0.03, "substeps": 6}

    results = []
    for n in args.num_envs:
        steps = max(8, args.env_steps // n)
        r = bench_ours(n, steps, args.rounds, args.threads)
        results.append({"num_envs": n, "steps_per_round": steps, **r})
        if args.json:  # a run cut short keeps the sizes it finished; the complete payload replaces it below
            write_json(args.json, {"benchmark": "env", "partial": True, "machine": machine_info(), "settings": settings,
                                   "results": results})

    from torchrl_mmppo.envs.motions import MotionLibrary

    clip_ids = MotionLibrary().clip_ids
    try:
        dm = bench_dm_control(clip_ids, args.dm_seconds)
    except Exception as err:  # noqa: BLE001 - the comparison is optional; say why it is missing
        dm = {"steps_per_s": None, "error": f"{type(err).__name__}: {err}"}

    header = ["num_envs", "env steps/s", "task steps/s", "task share", "rollout steps/s", "batch steps/s",
              "ceiling", "ratio"]
    rows = [[r["num_envs"], r["env_steps_per_s"], r["task_steps_per_s"], r["task_share"], r["rollout_steps_per_s"],
             r["batch_steps_per_s"], r["ceiling_steps_per_s"], r["ratio"]] for r in results]
    print(format_table(header, rows))
    if dm.get("steps_per_s") is not None:
        print(f"\ndm_control MultiClipMocapTracking ({dm['num_clips']} clips, one env): {dm['steps_per_s']:.1f} steps/s")
        best = max(results, key=lambda r: r["env_steps_per_s"])
        print(f"HumanoidMimicEnv at {best['num_envs']} envs: {best['env_steps_per_s'] / dm['steps_per_s']:.1f}x dm_control")
    else:
        print(f"\ndm_control comparison unavailable: {dm['error']}")
    info = machine_info()
    info["load_average_before"] = list(load_before)
    print(f"\nload average before/after: {load_before} / {info['load_average_1_5_15']} on {info['cpu_count']} cores")
    payload = {
        "benchmark": "env",
        "machine": info,
        "settings": settings,
        "results": results,
        "ratio": {str(r["num_envs"]): r["ratio"] for r in results},
        "dm_control": dm,
        "target": {"ratio_at_256": 0.8, "task_share_at_256": 0.05},
    }
    return report(payload, args.json)


if __name__ == "__main__":
    main()
