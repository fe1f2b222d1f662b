"""Play an exported policy in ``HumanoidMimicEnv``: eval metrics, film strip and MP4, without the training stack.

:func:`play` builds the raw env from ``policy.json`` (no normaliser, no action transform: both are
inside the export), feeds the exported module the flat observations and the reference action the
way a robot program would, and reports what ``eval`` reports for the source run
(:func:`torchrl_mmppo.rollout.rollout_episodes`, the same clips, start states and seed). On this path run only
the env, :mod:`torchrl_mmppo.rollout` and :mod:`torchrl_mmppo.deploy.runtime`: no TorchRL loss,
collector or trainer, and no checkpoint.

Example:
    >>> results, files, note = play("runs/X/export", clips=["CMU_016_22"])      # doctest: +SKIP
    >>> results["overall"]["success_rate"], results["baseline"]["overall"]["success_rate"]  # doctest: +SKIP
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from torchrl_mmppo.deploy.runtime import ExportedPolicy, ExportError
from torchrl_mmppo.rollout import evaluate_episodes, record_episode, write_media
from torchrl_mmppo.transforms.action_modes import zero_action_control

__all__ = ["play", "make_play_env"]



def make_play_env(metadata: dict[str, Any], *, num_envs: int, clips: Sequence[str] | None = None, seed: int):
    """The raw ``HumanoidMimicEnv`` of the exported stage (``metadata["env"]``), optionally on other clips.

    Example:
        >>> env = make_play_env({"env": {"clips": None, "fixed_base": False}}, num_envs=2, clips=["CMU_016_22"], seed=0)
        >>> env.batch_size, env.core.clip_ids
        (torch.Size([2]), ('CMU_016_22',))
    """
    from torchrl_mmppo.envs import HumanoidMimicEnv, MotionLibrary
    from torchrl_mmppo.envs.humanoid_mimic import RewardWeights

    kwargs = dict(metadata["env"])
    kwargs["reward_weights"] = RewardWeights(**kwargs.get("reward_weights") or {})
    if clips is not None:
        kwargs["clips"] = list(clips)
    motions = kwargs.pop("motions", None)
    if motions is not None:
        kwargs["motion_library"] = MotionLibrary.from_motions(motions, clips=kwargs.pop("clips"))
    return HumanoidMimicEnv(num_envs=num_envs, seed=seed, **kwargs)


def _exported_actor(policy: ExportedPolicy, env):
    """A ``td -> td`` policy for ``env`` that writes the exported module's ``"action"``."""
    core = env.core
    residual = "reference_action" in policy.input_names

    def act(td):
        reference_action = core.reference_action(1) if residual else None
        return td.set("action", policy(*policy.inputs_from(td, reference_action)))

    return act


def _action_mode(metadata: dict[str, Any]) -> str:
    """The exported policy's action mode (exports older than ``policy.json``'s ``"action"`` were residual or absolute)."""
    if "action" in metadata:
        return metadata["action"]["action_mode"]
    return "reference_residual" if any(i["name"] == "reference_action" for i in metadata["inputs"]) else "absolute"


def _zero_action_control(env, metadata: dict[str, Any]):
    """``eval``'s baseline on the raw env: the command of a zero policy action in the export's action mode
    (the next reference pose, the default pose of ``policy.json``, or mid-range)."""
    core = env.core
    mode = _action_mode(metadata)
    if mode == "default_offset":
        hold = torch.tensor(metadata["action"]["default_action"], dtype=torch.float32)
        return lambda td: td.set("action", hold.expand(*td.batch_size, -1).clone())
    if mode == "absolute" and "action" in metadata:
        return lambda td: td.set("action", torch.zeros(*td.batch_size, env.action_spec.shape[-1]))
    return lambda td: td.set("action", torch.as_tensor(core.reference_action(1), dtype=torch.float32))


def _check_count(value, name: str) -> int | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ExportError(f"{name} must be an integer >= 1, got {value!r}")
    return value


@torch.no_grad()
def play(export_dir: str | Path, *, clips: Sequence[str] | None = None, episodes: int | None = None,
         max_steps: int | None = None, out: str | Path | None = None, render: bool = True,
         render_steps: int | None = None, baseline: bool = True,
         seed: int | None = None) -> tuple[dict[str, Any], list[Path], str | None]:
    """Evaluate (and render) an exported policy as ``eval`` does; writes ``eval.json`` (and media) into ``out``.

    Args:
        export_dir: a folder written by :func:`~torchrl_mmppo.deploy.export.export_policy`.
        clips: clip ids to play, any of the library (default: the source stage's training and held-out
            clips, as ``eval`` does).
        episodes, max_steps: episodes per clip and step cap (default: ``eval``'s, from ``policy.json``:
            the run's ``eval_episodes``, and no cap: to the clip's end).
        out: output folder (default ``<export_dir>/play``).
        render: also write ``filmstrip_stage<s>_<clip>.png`` and ``clip_stage<s>_<clip>.mp4`` of the
            first clip (default: the stage's first training clip, as ``render`` does).
        render_steps: control steps rendered (default: the run's ``render_steps``).
        baseline: also play the zero-action control of the export's action mode (``"baseline"``, as in ``eval``).
        seed: start-state seed (default: ``eval``'s).

    Returns ``(results, files, note)``: the eval results, the files written, and a note when the
    rendering was skipped or fell back to GIF.
    """
    from torchrl_mmppo.envs import MotionLibrary
    from torchrl_mmppo.envs.motion_io import check_files

    export_dir = Path(export_dir)
    policy = ExportedPolicy.load(export_dir)
    meta = policy.metadata
    ev = meta["eval"]
    episodes = _check_count(episodes, "--episodes") or ev["episodes"]
    max_steps = _check_count(max_steps, "--max-steps")
    render_steps = _check_count(render_steps, "--steps") or ev["render_steps"]
    seed = ev["seed"] if seed is None else seed
    out = export_dir / "play" if out is None else Path(out)
    ids = list(dict.fromkeys(clips)) if clips is not None else list(ev["clips"])
    check_files(meta.get("motions"), str(export_dir / "policy.json"))
    motions = meta["env"].get("motions")
    every = (MotionLibrary.from_motions(motions) if motions is not None else MotionLibrary()).clip_ids
    unknown = [c for c in ids if c not in every]
    if unknown or not ids:
        raise ExportError(f"--clips: unknown clip id(s) {unknown or ids} (python -m torchrl_mmppo clips lists them)")
    split = {c: ev["split"].get(c, "other") for c in ids}
    clip_index = np.repeat(np.arange(len(ids)), episodes)
    stage = int(meta["source"]["stage"])

    def run(kind: str):
        env = make_play_env(meta, num_envs=len(clip_index), clips=ids, seed=seed)
        actor = _exported_actor(policy, env) if kind == "policy" else _zero_action_control(env, meta)
        return evaluate_episodes(env, actor, clip_index, ids, split, ref_steps=meta["env"]["ref_steps"],
                                 max_steps=max_steps)

    per_clip, overall, by_split, dt = run("policy")
    results = {"export": str(export_dir), "format": meta["format"], "network": meta["network"], "stage": stage,
               "iteration": int(meta["source"]["iteration"]), "clips": ids, "episodes_per_clip": episodes,
               "max_steps": max_steps, "deterministic": True, "control_dt": dt, "overall": overall,
               "per_clip": per_clip}
    if by_split:
        results["overall_by_split"] = by_split
    if baseline:
        b_clip, b_overall, b_split, _ = run("baseline")
        results["baseline"] = {**zero_action_control(_action_mode(meta)), "overall": b_overall, "per_clip": b_clip, **({"overall_by_split": b_split} if b_split else {})}
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "eval.json"]
    files[0].write_text(json.dumps(results, indent=2))
    note = None
    if render:
        from torchrl_mmppo.envs.render import gl_backend_error

        reason = gl_backend_error()
        if reason is not None:
            return results, files, f"rendering skipped: {reason}"
        clip = ids[0] if clips is not None else ev["render_clip"]
        env = make_play_env(meta, num_envs=1, clips=[clip], seed=seed)
        agent, reference = record_episode(env, _exported_actor(policy, env), steps=render_steps)
        env.close()
        media, note = write_media(agent, reference, out, stem=f"stage{stage}_{clip}", dt=dt, label=clip)
        files += media
    return results, files, note
