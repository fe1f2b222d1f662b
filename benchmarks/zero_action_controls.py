"""The zero-action control of every action mode on a study's clips: what acting 0 does, before any learning.

For each mode of :data:`~torchrl_mmppo.transforms.action_modes.ACTION_MODES` the full-physics env of a
preset (default ``walk``: the 4 benchmark walks) is built in that mode and a policy that always acts 0 is
evaluated as ``eval`` evaluates a checkpoint: every clip from its first frame to its end, deterministic,
``episodes`` per clip. In ``reference_residual`` that holds the next reference pose (the zero-residual
control beside every learning result); in ``default_offset`` it holds the fixed standing pose; in
``absolute`` every actuator sits at mid-range. The row a learning curve in that mode starts from.

Run ``python benchmarks/zero_action_controls.py --json benchmarks/results/action_modes/controls.json``
(about a minute on 2 cores).

Example:
    >>> rows = controls(preset="smoke", modes=["default_offset"], clips=["CMU_016_22"], max_steps=5)  # doctest: +SKIP
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import format_table, machine_info, report  # noqa: E402

METRICS = ("success_rate", "episode_s", "full_episode_s", "joint_error_rad", "mpjpe_local_mm")


def controls(*, preset: str = "walk", modes=None, clips=None, episodes: int = 1, max_steps: int | None = None) -> dict:
    """``{mode: {"overall": ..., "per_clip": ...}}`` of the zero-action control of each mode."""
    import copy

    from torchrl_mmppo.rollout import evaluate_episodes
    from torchrl_mmppo.training import make_config
    from torchrl_mmppo.training.components import make_env, split_clips
    from torchrl_mmppo.training.evaluate import ZeroResidualPolicy
    from torchrl_mmppo.transforms.action_modes import ACTION_MODES, zero_action_control

    out = {}
    for mode in modes or ACTION_MODES:
        cfg = make_config(preset, overrides=[f"env.action_mode={mode}"])
        scfg = copy.deepcopy(cfg.stage2)
        if clips is not None:
            scfg.env.clips, scfg.env.eval_clips = list(clips), None
        ids = split_clips(scfg.env)[0]
        clip_index = np.repeat(np.arange(len(ids)), episodes)
        env = make_env(scfg, seed=12345, num_envs=len(clip_index), freeze_normalizer=True)
        env.base_env.root_assist_scale = 0.0
        per_clip, overall, _, _ = evaluate_episodes(env, ZeroResidualPolicy(env.action_spec.shape[-1]), clip_index,
                                                    ids, {c: "train" for c in ids}, ref_steps=scfg.env.ref_steps,
                                                    max_steps=max_steps)
        out[mode] = {**zero_action_control(mode), "overall": overall, "per_clip": per_clip}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="walk")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    rows = controls(preset=args.preset, episodes=args.episodes)
    table = format_table(["mode", "control", *METRICS],
                         [[m, r["name"], *(r["overall"][k] for k in METRICS)] for m, r in rows.items()])
    return report({"benchmark": "zero_action_controls", "preset": args.preset, "episodes": args.episodes,
                   "controls": rows, "machine": machine_info()}, args.json, table)


if __name__ == "__main__":
    main()
