"""The stage-1 -> stage-2 hand-off of the observation normaliser, measured on a finished stage 1.

Two numbers per stage-1 checkpoint:

* **How far full physics moves the observations** from what stage 1 saw: per observation term, the
  standard deviation of stage-2 data over stage 1's (median and max over the term's dims) and the
  largest shift of a mean, in stage-1 standard deviations. Stage-2 statistics come from ``--stage2``
  (a stage-2 checkpoint of the same run; with ``stage2.normalizer_handoff_weight=0.01`` its statistics
  are its own data's) or, without it, from one iteration of stage-2 data collected here.
* **What the stage-1 actor does in full physics** (no root assist; deterministic; one episode per clip
  from its first frame to its end, as ``learning.py`` evaluates) with the normaliser handed off at weight
  ``w`` (:func:`~torchrl_mmppo.training.components.weigh_normalizer_state`): ``w = 1`` is stage 1's
  statistics; for ``w < 1`` they first see one training iteration of stage-2 data (the env's
  ``num_envs`` x ``ppo.steps_per_env`` steps from random frames, the stage-1 actor acting), then are
  frozen. Beside it the zero-residual control (hold the next reference pose).

Run ``python benchmarks/handoff_probe.py RUN/stage1/checkpoints/ckpt_00000100.pt
[--stage2 RUN/stage2/checkpoints/ckpt_00000025.pt] --json benchmarks/results/handoff_probe.json``
(one thread; a few minutes).
"""
from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import format_table, load_average, machine_info, report  # noqa: E402

WEIGHTS = (1.0, 0.01, 0.0)
SEP = ".-|-."


def observation_spread(stage1_norm: dict, stage2_norm: dict) -> dict[str, dict]:
    """Per normalised observation term: stage-2 std / stage-1 std (median, max over dims) and the largest
    mean shift in stage-1 stds (stds floored at the normaliser's eps, 1e-2).

    Example:
        >>> import torch
        >>> s1 = {"_extra_state": {"loc.-|-.observation.-|-.x": torch.tensor([0.0]),
        ...                        "var.-|-.observation.-|-.x": torch.tensor([1.0])}}
        >>> s2 = {"_extra_state": {"loc.-|-.observation.-|-.x": torch.tensor([1.0]),
        ...                        "var.-|-.observation.-|-.x": torch.tensor([5.0])}}
        >>> observation_spread(s1, s2)["observation/x"]
        {'dims': 1, 'std_ratio_median': 2.0, 'std_ratio_max': 2.0, 'mean_shift_max': 1.0}
    """
    a, b = stage1_norm["_extra_state"], stage2_norm["_extra_state"]
    out = {}
    for key in a:
        moment, *term = key.split(SEP)  # "loc.-|-.observation.-|-.joint_pos"
        if moment != "loc" or term[:1] not in (["observation"], ["ref_observation"]):
            continue
        var = SEP.join(["var", *term])
        s1 = (a[var] - a[key] ** 2).clamp_min(0).sqrt().clamp_min(1e-2)
        s2 = (b[var] - b[key] ** 2).clamp_min(0).sqrt().clamp_min(1e-2)
        ratio = s2 / s1
        out["/".join(term)] = {"dims": ratio.numel(), "std_ratio_median": float(ratio.median()),
                               "std_ratio_max": float(ratio.max()),
                               "mean_shift_max": float(((b[key] - a[key]).abs() / s1).max())}
    return out


def _actor(env, cfg, state):
    from torchrl_mmppo.training.components import make_networks

    actor, _ = make_networks(env, cfg.network)
    actor.load_state_dict(state["actor"])
    return actor.eval()


def stage2_statistics(state: dict, cfg, weight: float, *, seed: int = 7) -> dict:
    """The normaliser's state after one training iteration of stage-2 data, started from stage 1's at ``weight``."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_mmppo.training.components import make_env, weigh_normalizer_state

    s2 = copy.deepcopy(cfg.stage2)
    env = make_env(s2, seed=seed, normalizer_state=weigh_normalizer_state(state["normalizer"], weight))
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            env.rollout(s2.ppo.steps_per_env, _actor(env, cfg, state), break_when_any_done=False)
        return env.transform[0].state_dict()
    finally:
        env.close()


def full_physics_episode(state: dict, cfg, normalizer: dict | None, *, zero_residual: bool = False) -> dict:
    """Deterministic episodes (one per clip, from its first frame, no assist) under stage 2's physics."""
    import numpy as np

    from torchrl_mmppo.rollout import evaluate_episodes
    from torchrl_mmppo.training.components import make_env, split_clips
    from torchrl_mmppo.training.evaluate import ZeroResidualPolicy

    s2 = copy.deepcopy(cfg.stage2)
    ids = split_clips(s2.env)[0]
    s2.env.clips, s2.env.eval_clips = ids, None
    clip_index = np.arange(len(ids))
    env = make_env(s2, seed=12345, num_envs=len(ids), normalizer_state=normalizer, freeze_normalizer=True)
    env.base_env.root_assist_scale = 0.0
    policy = ZeroResidualPolicy(env.action_spec.shape[-1]) if zero_residual else _actor(env, cfg, state)
    _, overall, _, _ = evaluate_episodes(env, policy, clip_index, ids, {c: "train" for c in ids},
                                         ref_steps=s2.env.ref_steps, max_steps=None)
    return {k: float(overall[k]) for k in ("success_rate", "episode_s", "mpjpe_local_mm")}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("stage1", type=Path, help="a stage-1 checkpoint")
    parser.add_argument("--stage2", type=Path, default=None, help="a stage-2 checkpoint of the same run")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    import torch

    from torchrl_mmppo.training.checkpoint import CheckpointManager
    from torchrl_mmppo.training.components import weigh_normalizer_state
    from torchrl_mmppo.training.config import config_from_dict

    torch.set_num_threads(1)
    load_start = load_average()
    state = CheckpointManager.load(args.stage1)
    if int(state["stage"]) != 1:
        raise SystemExit(f"{args.stage1} is a stage-{state['stage']} checkpoint; give a stage-1 checkpoint")
    cfg = config_from_dict(state["config"])
    cfg.stage2.env.nthread = 1
    refitted = {w: stage2_statistics(state, cfg, w) for w in WEIGHTS if w < 1.0}
    if args.stage2 is not None:
        later = CheckpointManager.load(args.stage2)
        if int(later["stage"]) != 2:
            raise SystemExit(f"--stage2 {args.stage2} is a stage-{later['stage']} checkpoint")
        stage2_norm, source = later["normalizer"], f"{args.stage2} (iteration {later['iteration']})"
    else:
        stage2_norm, source = refitted[0.0], "one iteration of stage-2 data collected by the stage-1 actor"
    spread = observation_spread(state["normalizer"], stage2_norm)
    episodes = {f"w={w}": full_physics_episode(state, cfg, weigh_normalizer_state(state["normalizer"], 1.0)
                                              if w == 1.0 else refitted[w]) for w in WEIGHTS}
    episodes["zero_residual"] = full_physics_episode(state, cfg, state["normalizer"], zero_residual=True)
    rows = [[name, v["dims"], v["std_ratio_median"], v["std_ratio_max"], v["mean_shift_max"]]
            for name, v in sorted(spread.items(), key=lambda kv: -kv[1]["std_ratio_max"])]
    text = (f"stage-2 statistics: {source}\n"
            + format_table(["term", "dims", "std ratio (median)", "std ratio (max)", "max mean shift (stage-1 stds)"],
                           rows)
            + "\n\n" + format_table(["normaliser", "success", "episode (s)", "MPJPE local (mm)"],
                                    [[k, v["success_rate"], v["episode_s"], v["mpjpe_local_mm"]]
                                     for k, v in episodes.items()]))
    payload = {"stage1_checkpoint": str(args.stage1), "stage2_statistics": source, "spread": spread,
               "full_physics": episodes, "machine": machine_info(load_start)}
    return report(payload, args.json, text)


if __name__ == "__main__":
    main()
