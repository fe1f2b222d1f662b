"""Evaluation and rendering of a trained stage from its checkpoint.

:func:`evaluate_checkpoint` rebuilds the stage's env (observation normaliser loaded and frozen) and
its student actor, starts ``episodes`` humanoids at the FIRST frame of every clip, runs deterministic
actions (the Gaussian mean) and reports per clip and overall:

- ``success_rate``: fraction of episodes that reach the clip's end (or the step cap ``max_steps``)
  without terminating on the tracking-error threshold;
- ``joint_error_rad``: mean absolute joint-angle error over the episode's steps;
- ``mpjpe_mm`` / ``mpjpe_local_mm``: mean per-body position error, global and root-relative;
- ``episode_steps``: steps survived.

:func:`render_checkpoint` renders one episode of the agent beside the reference ghost to a PNG film
strip and an MP4 (GIF when no ffmpeg writer is installed); without an OpenGL backend it returns a note
saying why instead of failing.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.components import make_env, make_networks
from torchrl_mmppo.training.config import config_from_dict

__all__ = ["evaluate_checkpoint", "render_checkpoint", "load_policy"]


def load_policy(ckpt: str | Path, *, num_envs: int, seed: int = 12345):
    """``(env, actor, state, stage_config)`` for a checkpoint: env with the frozen normaliser, actor in eval mode."""
    state = CheckpointManager.load(ckpt)
    cfg = config_from_dict(state["config"])
    scfg = cfg.stage(int(state["stage"]))
    env = make_env(scfg, seed=seed, num_envs=num_envs, normalizer_state=state["normalizer"], freeze_normalizer=True)
    actor, _ = make_networks(env, cfg.network)
    actor.load_state_dict(state["actor"])
    actor.eval()
    return env, actor, state, scfg


def _reset_at_clip_starts(env, clips: np.ndarray):
    """Reset every env of ``env`` (transforms included) at the first frame of its clip, reference kept."""
    return env.reset(clip_index=clips, frame_index=0, ref_mask=True)


@torch.no_grad()
def evaluate_checkpoint(ckpt: str | Path, *, episodes: int = 2, max_steps: int = 300) -> dict[str, Any]:
    """Per-clip and overall tracking metrics of a checkpoint's policy (see the module docstring)."""
    state = CheckpointManager.load(ckpt)
    cfg = config_from_dict(state["config"])
    n_clips = len(cfg.stage(int(state["stage"])).env.clips or []) or None
    if n_clips is None:
        from torchrl_mmppo.envs import MotionLibrary

        n_clips = MotionLibrary().num_clips
    env, actor, state, _ = load_policy(ckpt, num_envs=n_clips * episodes)
    core = env.base_env.core
    clips = np.repeat(np.arange(core.reference.length.shape[0]), episodes)
    n = len(clips)
    alive = torch.ones(n, dtype=torch.bool)
    terminated = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n)
    sums = {k: torch.zeros(n) for k in ("joint_error", "mpjpe", "mpjpe_local")}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = _reset_at_clip_starts(env, clips)
        for _ in range(max_steps):
            td = actor(td)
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
    env.close()
    per_steps = steps.clamp_min(1)
    metrics = {
        "success": (~terminated).float(),
        "joint_error_rad": sums["joint_error"] / per_steps,
        "mpjpe_mm": sums["mpjpe"] / per_steps,
        "mpjpe_local_mm": sums["mpjpe_local"] / per_steps,
        "episode_steps": steps,
    }
    ids = core.clip_ids
    per_clip = {}
    for c in range(len(ids)):
        sel = torch.as_tensor(clips == c)
        per_clip[ids[c]] = {
            "success_rate": float(metrics["success"][sel].mean()),
            **{k: float(v[sel].mean()) for k, v in metrics.items() if k != "success"},
        }
    summary = {"success_rate": float(metrics["success"].mean()),
               **{k: float(v.mean()) for k, v in metrics.items() if k != "success"}}
    return {"checkpoint": str(ckpt), "stage": int(state["stage"]), "iteration": int(state["iteration"]),
            "episodes_per_clip": episodes, "max_steps": max_steps, "deterministic": True,
            "summary": summary, "per_clip": per_clip}


@torch.no_grad()
def render_checkpoint(ckpt: str | Path, out_dir: str | Path, *, steps: int = 90, clip: int = 0,
                      frames_in_strip: int = 8) -> tuple[list[Path], str | None]:
    """Film strip (PNG) and clip (MP4 or GIF) of the agent beside the reference; ``(files, note)``.

    ``note`` explains a skipped rendering (no OpenGL backend, ...) and is ``None`` on success.
    """
    out_dir = Path(out_dir)
    from torchrl_mmppo.envs.render import gl_backend_error, render_filmstrip, render_video

    reason = gl_backend_error()
    if reason is not None:
        return [], f"rendering skipped: {reason}"
    env, actor, state, _ = load_policy(ckpt, num_envs=1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = _reset_at_clip_starts(env, np.array([clip]))
        env.base_env.start_recording(0)
        ended = False
        for _ in range(steps):
            td = actor(td)
            td, td_next = env.step_and_maybe_reset(td)
            if bool(td.get(("next", "done")).any()):
                ended = True
                break
            td = td_next
        agent, reference = env.base_env.stop_recording()
    if ended:  # the recorder also saw the automatic reset that followed the last step
        agent, reference = agent[:-1], reference[:-1]
    env.close()
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = int(state["stage"])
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
