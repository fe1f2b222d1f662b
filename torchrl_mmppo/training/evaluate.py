"""Evaluation and rendering of a trained stage from its checkpoint, on any clips of the library.

:func:`evaluate_checkpoint` rebuilds the stage's env (observation normaliser loaded and frozen) and
its student actor, starts ``episodes`` humanoids at the FIRST frame of every requested clip, runs
deterministic actions (the Gaussian mean) and reports per clip and under ``"overall"``:

- ``success_rate``: fraction of episodes that reach the clip's end (truncation) without terminating
  on the tracking-error threshold. An episode cut by ``max_steps`` before its clip's end is NOT a
  success (it counts in ``cut_rate``). Training's ``train/success_rate`` is a different number:
  training episodes start at random frames, so they are shorter than a clip and end sooner;
- ``episode_steps`` / ``episode_s``: steps (seconds) survived, next to ``full_episode_steps`` /
  ``full_episode_s`` (an episode that reaches its clip's end: the env truncates ``ref_steps`` frames
  before the last one, since the observation looks that far ahead) and ``clip_s`` (the clip's length);
- ``joint_error_rad``: mean absolute joint-angle error over the episode's steps;
- ``mpjpe_mm`` / ``mpjpe_local_mm``: mean per-body position error, global and root-relative.

The same numbers for the zero-action control of the run's action mode (``env.action_mode``) come under
``"baseline"``: every learning result needs it beside it. With the default ``reference_residual`` it is
the zero-residual control, a policy that only holds the next reference pose (in stage 1 it tracks every
clip); with ``default_offset`` it holds the default standing pose (:func:`~torchrl_mmppo.transforms.action_modes.zero_action_control`).
Clips of the run's held-out split (``env.eval_clips``) are marked ``"held_out"`` and summarised
separately under ``"overall_by_split"``.

A stage trained with the root assist (``assist.enabled``) is evaluated without it, and so is its
zero-residual control: the env's ``root_assist_scale`` is 0 (what the policy can do on its own).

Deterministic actions from a fixed first frame make the episodes of one clip identical up to
thread-level physics nondeterminism; ``episodes > 1`` is a check of that, not more statistics.

:func:`render_checkpoint` renders one episode of the agent beside the reference ghost to a PNG film
strip (every frame labelled with its time and clip id, the agent and the reference marked) and an
MP4 (GIF when no ffmpeg writer is installed); without an OpenGL backend it returns a note saying
why instead of failing.

Example:
    >>> ev = evaluate_checkpoint("runs/X/stage2/checkpoints/ckpt_00000150.pt",
    ...                          clips=["CMU_016_22"], episodes=1)               # doctest: +SKIP
    >>> ev["overall"]["success_rate"], ev["baseline"]["overall"]["success_rate"]  # doctest: +SKIP
    (0.0, 0.0)
"""
from __future__ import annotations

import copy
import numbers
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mmppo.rollout import METRICS, evaluate_episodes, record_episode, write_media
from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.components import make_env, make_networks, split_clips
from torchrl_mmppo.training.motion_data import check_checkpoint_motions
from torchrl_mmppo.training.config import config_from_dict
from torchrl_mmppo.transforms.action_modes import zero_action_control

__all__ = ["evaluate_checkpoint", "render_checkpoint", "load_policy", "check_positive_int", "METRICS",
           "ZeroResidualPolicy"]

def check_positive_int(value, name: str, *, allow_none: bool = False) -> int | None:
    """``value`` as an int >= 1 (``None`` passes if ``allow_none``); else ``ValueError`` naming ``name``.

    Example:
        >>> check_positive_int(3, "episodes")
        3
        >>> check_positive_int(-5, "max_steps")
        Traceback (most recent call last):
        ...
        ValueError: max_steps must be an integer >= 1, got -5
    """
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1{' or None' if allow_none else ''}, got {value!r}")
    return int(value)


def _resolve_clips(scfg, clips: Sequence[str] | None) -> tuple[list[str], dict[str, str]]:
    """The clip ids to evaluate and each one's split (``train``, ``held_out`` or ``other``)."""
    train, held_out = split_clips(scfg.env)
    if clips is None:
        ids = train + held_out
    else:
        if isinstance(clips, str):
            raise TypeError(f"clips must be a list of clip ids, got the string {clips!r}")
        ids = list(dict.fromkeys(clips))
        if not ids:
            raise ValueError("clips is empty: name at least one clip id (or None for the run's own clips)")
        from torchrl_mmppo.training.motion_data import run_library

        every = run_library(scfg.env.motions).clip_ids
        unknown = [c for c in ids if c not in every]
        if unknown:
            raise ValueError(f"unknown clip id(s) {unknown}; available: {list(every)}")
    split = {c: "held_out" if c in held_out else "train" if c in train else "other" for c in ids}
    return ids, split


def load_policy(ckpt: str | Path, *, num_envs: int, seed: int = 12345, clips: Sequence[str] | None = None,
                action_mode: str | None = None):
    """``(env, actor, state, stage_config)`` for a checkpoint: env with the frozen normaliser, actor in eval mode.

    Args:
        ckpt: a checkpoint file.
        num_envs: humanoids in the env.
        seed: seed of the env.
        clips: clip ids of the env (any of the library; ``None``: the stage's training clips).
        action_mode: the mode the checkpoint was trained in (``env.action_mode``), if the caller expects
            one: another is refused, naming both (``None``: take the checkpoint's).
    """
    state = CheckpointManager.load(ckpt)
    cfg = config_from_dict(state["config"])
    scfg = copy.deepcopy(cfg.stage(int(state["stage"])))
    if clips is not None:
        scfg.env.clips, scfg.env.eval_clips = list(clips), None
    if action_mode is not None and action_mode != scfg.env.action_mode:
        raise ValueError(f"{str(ckpt)!r} was trained with env.action_mode={scfg.env.action_mode!r}, not {action_mode!r}: "
                         "its policy's actions mean something else in another mode; use the checkpoint's mode")
    scfg.env.backend = "mujoco"  # evaluation on the CPU with MuJoCo C, whatever engine trained the policy
    env = make_env(scfg, seed=seed, num_envs=num_envs, normalizer_state=state["normalizer"], freeze_normalizer=True)
    env.base_env.root_assist_scale = 0.0  # a policy is judged without the training-time root assist
    actor, _ = make_networks(env, cfg.network)
    actor.load_state_dict(state["actor"])
    actor.eval()
    return env, actor, state, scfg


class ZeroResidualPolicy(torch.nn.Module):
    """The control policy: writes ``"action"`` = 0, i.e. (with residual actions) hold the next reference pose.

    Example:
        >>> from tensordict import TensorDict
        >>> td = ZeroResidualPolicy(56)(TensorDict({}, batch_size=[3]))
        >>> td["action"].shape, float(td["action"].abs().sum())
        (torch.Size([3, 56]), 0.0)
    """

    def __init__(self, action_dim: int):
        super().__init__()
        self.action_dim = int(action_dim)

    def forward(self, td):
        return td.set("action", torch.zeros(*td.batch_size, self.action_dim))


@torch.no_grad()
def evaluate_checkpoint(ckpt: str | Path, *, clips: Sequence[str] | None = None, episodes: int = 2,
                        max_steps: int | None = None, baseline: bool = True) -> dict[str, Any]:
    """Per-clip and overall tracking metrics of a checkpoint's policy (see the module docstring).

    Args:
        ckpt: a stage checkpoint file.
        clips: clip ids to evaluate, any of the library (``None``: the stage's training clips, then
            its held-out ``env.eval_clips``).
        episodes: episodes per clip (>= 1).
        max_steps: cap on an episode's steps (``None``: run to the clip's end); cut episodes fail.
        baseline: also evaluate the zero-action control of the run's action mode (``"baseline"`` in the result).
    """
    episodes = check_positive_int(episodes, "episodes")
    max_steps = check_positive_int(max_steps, "max_steps", allow_none=True)
    state = CheckpointManager.load(ckpt)
    check_checkpoint_motions(ckpt)
    scfg = config_from_dict(state["config"]).stage(int(state["stage"]))
    ids, split = _resolve_clips(scfg, clips)
    clip_index = np.repeat(np.arange(len(ids)), episodes)

    def run(policy_kind: str) -> tuple[dict, dict, dict, float]:
        env, actor, _, _ = load_policy(ckpt, num_envs=len(clip_index), clips=ids)
        policy = actor if policy_kind == "policy" else ZeroResidualPolicy(env.action_spec.shape[-1])
        return evaluate_episodes(env, policy, clip_index, ids, split, ref_steps=scfg.env.ref_steps,
                                 max_steps=max_steps)

    per_clip, overall, by_split, dt = run("policy")
    out = {"checkpoint": str(ckpt), "stage": int(state["stage"]), "iteration": int(state["iteration"]),
           "clips": ids, "episodes_per_clip": episodes, "max_steps": max_steps, "deterministic": True,
           "control_dt": dt, "overall": overall, "per_clip": per_clip}
    if by_split:
        out["overall_by_split"] = by_split
    if baseline:
        b_clip, b_overall, b_split, _ = run("baseline")
        out["baseline"] = {**zero_action_control(scfg.env.action_mode), "overall": b_overall, "per_clip": b_clip, **({"overall_by_split": b_split} if b_split else {})}
    return out


@torch.no_grad()
def render_checkpoint(ckpt: str | Path, out_dir: str | Path, *, steps: int | None = 90, clip: str | None = None,
                      frames_in_strip: int = 8, name: str | None = None) -> tuple[list[Path], str | None]:
    """Film strip (PNG) and clip (MP4 or GIF) of the agent beside the reference; ``(files, note)``.

    Args:
        ckpt: a stage checkpoint file.
        out_dir: folder of the files ``filmstrip_<name>.png`` and ``clip_<name>.mp4``.
        steps: control steps to render at most (``None``: to the clip's end or the fall).
        clip: clip id (any of the library; ``None``: the stage's first training clip).
        frames_in_strip: frames of the film strip.
        name: file stem (default ``stage<N>_<clip>``).

    ``note`` explains a skipped rendering (no OpenGL backend, ...) and is ``None`` on success.
    """
    steps = check_positive_int(steps, "steps", allow_none=True)
    frames_in_strip = check_positive_int(frames_in_strip, "frames_in_strip")
    out_dir = Path(out_dir)
    from torchrl_mmppo.envs.render import gl_backend_error

    reason = gl_backend_error()
    if reason is not None:
        return [], f"rendering skipped: {reason}"
    state = CheckpointManager.load(ckpt)
    check_checkpoint_motions(ckpt)
    scfg = config_from_dict(state["config"]).stage(int(state["stage"]))
    clip_id = _resolve_clips(scfg, None if clip is None else [clip])[0][0]
    env, actor, state, _ = load_policy(ckpt, num_envs=1, clips=[clip_id])
    dt = float(env.base_env.control_dt)
    limit = steps if steps is not None else int(env.base_env.motion_library.lengths[0])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        agent, reference = record_episode(env, actor, steps=limit)
    env.close()
    stem = name or f"stage{int(state['stage'])}_{clip_id}"
    return write_media(agent, reference, out_dir, stem=stem, dt=dt, label=clip_id, frames_in_strip=frames_in_strip)
