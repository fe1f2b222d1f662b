"""The largest per-world contact and constraint counts MuJoCo Warp reaches on falling humanoids (sizes ``nconmax`` / ``njmax``).

    python benchmarks/warp_contact_counts.py [--worlds 16] [--steps 60] [--json PATH]

MuJoCo Warp pools contacts over worlds (``naconmax = nconmax * nworld``) and checks two global
counters against the pool after every step: ``ncollision``, the broadphase's candidate geom pairs, and
``nacon``, the narrowphase's contacts; constraint rows (``nefc``) are per world against ``njmax``.
This script steps ``--worlds`` humanoids on warp's CPU device, one ``mujoco_warp.step`` at a time
with buffers far larger than needed, and after every physics step counts per world: the broadphase
pairs (the ``worldid`` of each pair in the collision driver's pair buffer, kept by wrapping
``create_collision_context``), the contacts (``Data.contact.worldid[:nacon]``) and ``Data.nefc``.

Scenarios, each from mocap frames drawn over the bundled clips (the env's starts), 6 physics steps
per control step: ``random`` (uniform random actions in [-1, 1]: every humanoid falls and lies on the
floor), ``hold`` (the next reference pose plus N(0, 0.3) noise: walking, stumbling, falling) and
``drop`` (random actions after a 0.3 m lift). Each on the profiles ``dm_control`` and ``fast``
(pyramidal cones: 4 rows per contact instead of 3); ``fast_noself`` has a subset of their geom pairs.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import machine_info, report  # noqa: E402


def _starts(walker, library, n, rng, lift=0.0):
    import torch

    clips = torch.from_numpy(rng.integers(0, library.num_clips, n))
    frames = (torch.from_numpy(rng.random(n)) * (library.lengths[clips] - 1).double()).long()
    f = {k: v.double().numpy() for k, v in library.frame(clips, frames).items()}
    m = walker.model
    qpos, qvel = np.tile(m.qpos0, (n, 1)), np.zeros((n, m.nv))
    adr, values = walker.qpos(f["position"] + [0, 0, lift], f["quaternion"], f["joints"])
    qpos[:, adr] = values
    vadr, vvalues = walker.qvel(f["velocity"], f["angular_velocity"], f["joints_velocity"])
    qvel[:, vadr] = vvalues
    return qpos, qvel, np.clip(walker.pose_to_action(f["joints"]), -1, 1), clips, frames


def count(profile: str, scenario: str, worlds: int, steps: int, seed: int = 0) -> dict:
    import mujoco
    import mujoco_warp as mjw
    import torch
    import warp as wp
    from mujoco_warp._src import collision_driver

    from torchrl_mmppo.envs.motions import MotionLibrary
    from torchrl_mmppo.envs.physics.profiles import stepped_walker
    from torchrl_mmppo.envs.walker import build_walker_model

    walker = stepped_walker(build_walker_model(), profile)
    library = MotionLibrary()
    mjm = walker.model
    rng = np.random.default_rng(seed)
    qpos, qvel, hold, clips, frames = _starts(walker, library, worlds, rng, lift=0.3 if scenario == "drop" else 0.0)
    contexts = []
    make_context = collision_driver.create_collision_context

    def keep(*args, **kwargs):
        contexts[:] = [make_context(*args, **kwargs)]
        return contexts[0]

    collision_driver.create_collision_context = keep
    try:
        with wp.ScopedDevice("cpu"):
            m = mjw.put_model(mjm)
            m.opt.warn_overflow = 0
            d = mjw.put_data(mjm, mujoco.MjData(mjm), nworld=worlds, nconmax=256, njmax=1024)
            view = wp.to_torch
            view(d.qpos).copy_(torch.from_numpy(qpos))
            view(d.qvel).copy_(torch.from_numpy(qvel))
            act = view(d.act)
            act[:, mjm.actuator_actadr[walker.actuator_ids]] = torch.from_numpy(hold).float()
            mjw.forward(m, d)
            most = {"ncollision": np.zeros(worlds, int), "nacon": np.zeros(worlds, int), "nefc": np.zeros(worlds, int)}
            for k in range(steps):
                if scenario == "hold":
                    f = library.frame(clips, (frames + k + 1).clamp(max=library.lengths[clips] - 1))
                    target = walker.pose_to_action(f["joints"].double().numpy()) + 0.3 * rng.standard_normal((worlds, 56))
                else:
                    target = rng.uniform(-1, 1, (worlds, 56))
                ctrl = torch.zeros(worlds, mjm.nu)
                ctrl[:, walker.actuator_ids] = torch.from_numpy(np.clip(target, -1, 1)).float()
                view(d.ctrl).copy_(ctrl)
                for _ in range(6):
                    mjw.step(m, d)
                    ncol = int(d.ncollision.numpy()[0])
                    nacon = int(d.nacon.numpy()[0])
                    if ncol > d.naconmax or nacon > d.naconmax:
                        raise RuntimeError(f"the measuring buffers overflowed (ncollision {ncol}, nacon {nacon})")
                    pair_world = contexts[0].collision_worldid.numpy()[:ncol]
                    most["ncollision"] = np.maximum(most["ncollision"], np.bincount(pair_world, minlength=worlds))
                    most["nacon"] = np.maximum(most["nacon"], np.bincount(d.contact.worldid.numpy()[:nacon], minlength=worlds))
                    most["nefc"] = np.maximum(most["nefc"], d.nefc.numpy())
            height = float(view(d.qpos)[:, 2].median())
    finally:
        collision_driver.create_collision_context = make_context
    return {"max_per_world": {k: int(v.max()) for k, v in most.items()},
            "median_of_world_maxima": {k: float(np.median(v)) for k, v in most.items()},
            "final_median_root_height": height, "physics_steps": 6 * steps}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, default=16)
    parser.add_argument("--steps", type=int, default=60, help="control steps (6 physics steps each) per scenario")
    parser.add_argument("--profiles", nargs="+", default=["dm_control", "fast"])
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    results = {}
    for profile in args.profiles:
        for scenario in ("random", "hold", "drop"):
            r = count(profile, scenario, args.worlds, args.steps)
            results[f"{profile}/{scenario}"] = r
            print(f"{profile:12s} {scenario:7s} max per world {r['max_per_world']}  "
                  f"final median root height {r['final_median_root_height']:.2f} m", flush=True)
    overall = {k: max(r["max_per_world"][k] for r in results.values()) for k in ("ncollision", "nacon", "nefc")}
    payload = {"benchmark": "warp_contact_counts", "machine": machine_info(),
               "settings": {"worlds": args.worlds, "control_steps": args.steps, "device": "warp cpu"},
               "results": results, "max_per_world": overall}
    return report(payload, args.json, f"largest per world over every run: {overall}")


if __name__ == "__main__":
    main()
