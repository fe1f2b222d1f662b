"""Play an exported policy in ``HumanoidMimicEnv``: eval metrics, film strip and MP4, without the training stack.

:func:`play` builds the raw env from ``policy.json`` (no normaliser, no action transform: both are
inside the export), feeds the exported module the flat observations and the reference action the
way a robot program would, and reports what ``eval`` reports for the source run
(:func:`torchrl_mmppo.rollout.tracking_metrics`, the same start states and seed). On this path run only
the env, :mod:`torchrl_mmppo.rollout` and :mod:`torchrl_mmppo.deploy.runtime`: no TorchRL loss,
collector or trainer, and no checkpoint.

Example:
    >>> results, files, note = play("exports/run1", clips=["CMU_016_22"])      # doctest: +SKIP
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from torchrl_mmppo.deploy.runtime import ExportedPolicy, ExportError
from torchrl_mmppo.rollout import env_core, record_episode, tracking_metrics, write_media

__all__ = ["play", "make_play_env"]


def make_play_env(metadata: dict[str, Any], *, num_envs: int, clips: Sequence[str] | None = None, seed: int):
    """The raw ``HumanoidMimicEnv`` of the exported stage (``metadata["env"]``), optionally on other clips.

    Example:
        >>> env = make_play_env({"env": {"clips": None, "fixed_base": False}}, num_envs=2, clips=["CMU_016_22"], seed=0)
        >>> env.batch_size, env.core.clip_ids
        (torch.Size([2]), ('CMU_016_22',))
    """
    from torchrl_mmppo.envs import HumanoidMimicEnv
    from torchrl_mmppo.envs.humanoid_mimic import RewardWeights

    kwargs = dict(metadata["env"])
    kwargs["reward_weights"] = RewardWeights(**kwargs.get("reward_weights") or {})
    if clips is not None:
        kwargs["clips"] = list(clips)
    return HumanoidMimicEnv(num_envs=num_envs, seed=seed, **kwargs)


def _exported_actor(policy: ExportedPolicy, env):
    """A ``td -> td`` policy for ``env`` that writes the exported module's ``"action"``."""
    core = env_core(env)
    residual = "reference_action" in policy.input_names

    def act(td):
        reference_action = core.reference_action(1) if residual else None
        return td.set("action", policy(*policy.inputs_from(td, reference_action)))

    return act


@torch.no_grad()
def play(export_dir: str | Path, *, clips: Sequence[str] | None = None, episodes: int | None = None,
         max_steps: int | None = None, out: str | Path | None = None, render: bool = True,
         render_steps: int = 90, seed: int | None = None) -> tuple[dict[str, Any], list[Path], str | None]:
    """Evaluate (and render) an exported policy; writes ``eval.json`` (and media) into ``out``.

    Args:
        export_dir: a folder written by :func:`~torchrl_mmppo.deploy.export.export_policy`.
        clips: clip ids to play (default: the clips of the source stage, as ``eval`` does).
        episodes, max_steps, seed: episodes per clip, step cap, start-state seed (default: the values
            ``eval`` of the source run uses, from ``policy.json``).
        out: output folder (default ``<export_dir>/play``).
        render: also write ``filmstrip_stage<s>.png`` and ``clip_stage<s>.mp4`` of the first clip.
        render_steps: control steps rendered.

    Returns ``(results, files, note)``: the eval results, the files written, and a note when the
    rendering was skipped or fell back to GIF.
    """
    export_dir = Path(export_dir)
    policy = ExportedPolicy.load(export_dir)
    meta = policy.metadata
    episodes = episodes or meta["eval"]["episodes"]
    max_steps = max_steps or meta["eval"]["max_steps"]
    seed = meta["eval"]["seed"] if seed is None else seed
    out = export_dir / "play" if out is None else Path(out)
    n_clips = len(clips) if clips is not None else None
    if n_clips is None:
        n_clips = len(meta["env"]["clips"] or []) or None
    if n_clips is None:
        from torchrl_mmppo.envs import MotionLibrary

        n_clips = MotionLibrary().num_clips
    try:
        env = make_play_env(meta, num_envs=n_clips * episodes, clips=clips, seed=seed)
    except (KeyError, ValueError) as err:
        raise ExportError(f"--clips {list(clips or [])}: {err}") from err
    result = tracking_metrics(env, _exported_actor(policy, env), episodes=episodes, max_steps=max_steps)
    env.close()
    stage = int(meta["source"]["stage"])
    results = {"export": str(export_dir), "format": meta["format"], "network": meta["network"], "stage": stage,
               "iteration": int(meta["source"]["iteration"]), "episodes_per_clip": episodes,
               "max_steps": max_steps, "deterministic": True, **result}
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "eval.json"]
    files[0].write_text(json.dumps(results, indent=2))
    note = None
    if render:
        from torchrl_mmppo.envs.render import gl_backend_error

        reason = gl_backend_error()
        if reason is not None:
            return results, files, f"rendering skipped: {reason}"
        env = make_play_env(meta, num_envs=1, clips=clips, seed=seed)
        agent, reference = record_episode(env, _exported_actor(policy, env), steps=render_steps, clip=0)
        env.close()
        media, note = write_media(np.asarray(agent), np.asarray(reference), out, stage=stage)
        files += media
    return results, files, note
