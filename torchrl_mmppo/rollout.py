"""Deterministic tracking rollouts of any policy in ``HumanoidMimicEnv``: eval metrics and a recorded episode.

One implementation for ``eval``/``render`` of a training run (the TorchRL actor on the env with its
observation normaliser) and ``play`` of an exported policy (the exported module on the raw env), so
both report the same numbers for the same actions. A ``policy`` is any callable that reads the
env's tensordict and writes ``"action"`` into it.

:func:`tracking_metrics` starts ``episodes`` humanoids at the FIRST frame of every clip (reference
on) and reports per clip and overall:

- ``success_rate``: fraction of episodes that reach the clip's end (or the step cap ``max_steps``)
  without terminating on the tracking-error threshold;
- ``joint_error_rad``: mean absolute joint-angle error over the episode's steps;
- ``mpjpe_mm`` / ``mpjpe_local_mm``: mean per-body position error, global and root-relative;
- ``episode_steps``: steps survived.

Example:
    >>> from torchrl_mmppo.envs import HumanoidMimicEnv
    >>> env = HumanoidMimicEnv(num_envs=2, clips=["CMU_016_22"], seed=0)
    >>> zero = lambda td: td.set("action", torch.zeros(2, 56))
    >>> result = tracking_metrics(env, zero, episodes=2, max_steps=3)
    >>> result["summary"]["episode_steps"], list(result["per_clip"])
    (3.0, ['CMU_016_22'])
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["tracking_metrics", "record_episode", "write_media", "env_core"]

Policy = Callable[[TensorDictBase], TensorDictBase]


def env_core(env):
    """The ``MimicCore`` simulator behind ``env`` (a ``HumanoidMimicEnv`` or a ``TransformedEnv`` of one)."""
    return getattr(env, "base_env", env).core


@torch.no_grad()
def tracking_metrics(env, policy: Policy, *, episodes: int, max_steps: int) -> dict[str, Any]:
    """Per-clip and overall tracking metrics (module docstring) of ``policy`` on every clip of ``env``.

    ``env`` must hold ``episodes * number of clips`` humanoids; env ``i`` plays clip ``i // episodes``.
    Returns ``{"summary": {...}, "per_clip": {clip id: {...}}}``.
    """
    core = env_core(env)
    clips = np.repeat(np.arange(core.reference.length.shape[0]), episodes)
    n = len(clips)
    if n != core.num_envs:
        raise ValueError(f"the env holds {core.num_envs} humanoids; {episodes} episodes of "
                         f"{n // episodes} clips need {n}")
    alive = torch.ones(n, dtype=torch.bool)
    terminated = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n)
    sums = {k: torch.zeros(n) for k in ("joint_error", "mpjpe", "mpjpe_local")}
    td = env.reset(clip_index=clips, frame_index=0, ref_mask=True)
    for _ in range(max_steps):
        td = policy(td)
        td, td_next = env.step_and_maybe_reset(td)
        nxt = td.get("next")
        for k in sums:
            sums[k] += torch.where(alive, nxt.get(k).reshape(-1), torch.zeros(()))
        steps += alive.float()
        term = nxt.get("terminated").reshape(-1)
        done = nxt.get("done").reshape(-1)
        terminated |= alive & term
        alive &= ~done
        if not bool(alive.any()):
            break
        td = td_next
    per_steps = steps.clamp_min(1)
    metrics = {
        "success": (~terminated).float(),
        "joint_error_rad": sums["joint_error"] / per_steps,
        "mpjpe_mm": sums["mpjpe"] / per_steps,
        "mpjpe_local_mm": sums["mpjpe_local"] / per_steps,
        "episode_steps": steps,
    }
    per_clip = {}
    for c, clip_id in enumerate(core.clip_ids):
        sel = torch.as_tensor(clips == c)
        per_clip[clip_id] = {
            "success_rate": float(metrics["success"][sel].mean()),
            **{k: float(v[sel].mean()) for k, v in metrics.items() if k != "success"},
        }
    summary = {"success_rate": float(metrics["success"].mean()),
               **{k: float(v.mean()) for k, v in metrics.items() if k != "success"}}
    return {"summary": summary, "per_clip": per_clip}


@torch.no_grad()
def record_episode(env, policy: Policy, *, steps: int, clip: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(agent_qpos [T, 63], reference_qpos [T, 63])`` of one episode of ``policy`` from the first frame of ``clip``.

    ``env`` holds one humanoid; the episode stops after ``steps`` control steps or when it ends.
    """
    base = getattr(env, "base_env", env)
    td = env.reset(clip_index=np.array([clip]), frame_index=0, ref_mask=True)
    base.start_recording(0)
    ended = False
    for _ in range(steps):
        td = policy(td)
        td, td_next = env.step_and_maybe_reset(td)
        if bool(td.get(("next", "done")).any()):
            ended = True
            break
        td = td_next
    agent, reference = base.stop_recording()
    if ended:  # the recorder also saw the automatic reset that followed the last step
        agent, reference = agent[:-1], reference[:-1]
    return agent, reference


def write_media(agent: np.ndarray, reference: np.ndarray, out_dir: str | Path, *, stage: int,
                frames_in_strip: int = 8) -> tuple[list[Path], str | None]:
    """Film strip ``filmstrip_stage<stage>.png`` and clip ``clip_stage<stage>.mp4`` (GIF without ffmpeg).

    Returns ``(files, note)``; ``note`` says why the clip is a GIF, else ``None``.
    """
    from torchrl_mmppo.envs.render import render_filmstrip, render_video

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    strip = out_dir / f"filmstrip_stage{stage}.png"
    render_filmstrip(agent, reference, strip, n_frames=frames_in_strip)
    files = [strip]
    try:
        import imageio_ffmpeg  # noqa: F401

        ext = ".mp4"
    except ImportError:
        ext = ".gif"
    files.append(Path(render_video(agent, reference, out_dir / f"clip_stage{stage}{ext}")))
    note = None if ext == ".mp4" else "the clip is a GIF: install imageio-ffmpeg (torchrl-mmppo[video]) for MP4"
    return files, note
