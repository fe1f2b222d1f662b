"""Deterministic tracking rollouts of any policy in ``HumanoidMimicEnv``: eval metrics and a recorded episode.

One implementation for ``eval``/``render`` of a training run (the TorchRL actor on the env with its
observation normaliser, :mod:`torchrl_mmppo.training.evaluate`) and ``play`` of an exported policy
(the exported module on the raw env, :mod:`torchrl_mmppo.deploy.playback`), so both report the same
numbers for the same actions. A ``policy`` is any callable that reads the env's tensordict and writes
``"action"`` into it; the metrics are described in :mod:`torchrl_mmppo.training.evaluate`.

Example:
    >>> import numpy as np
    >>> from torchrl_mmppo.envs import HumanoidMimicEnv
    >>> env = HumanoidMimicEnv(num_envs=2, clips=["CMU_016_22"], seed=0)
    >>> zero = lambda td: td.set("action", torch.zeros(2, 56))
    >>> full_steps, clip_s, dt = clip_timing(env, ref_steps=5)
    >>> clip_index = np.zeros(2, dtype=np.int64)
    >>> episodes = rollout_episodes(env, zero, clip_index, 3, full_steps)
    >>> per_clip, overall, _ = metric_tables(episodes, clip_index, ["CMU_016_22"], {"CMU_016_22": "train"},
    ...                                      full_steps, clip_s, dt)
    >>> overall["episode_steps"], overall["cut_rate"]
    (3.0, 1.0)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["METRICS", "rollout_episodes", "metric_tables", "clip_timing", "evaluate_episodes", "record_episode",
           "write_media"]

#: Per-clip metrics of :func:`metric_tables` (``eval`` and ``play``), in table order.
METRICS = ("success_rate", "episode_steps", "episode_s", "full_episode_steps", "full_episode_s", "clip_s",
           "joint_error_rad", "mpjpe_mm", "mpjpe_local_mm", "cut_rate")


def rollout_episodes(env, policy, clip_index: np.ndarray, max_steps: int | None, full_steps: np.ndarray) -> dict:
    """Run every env from its clip's first frame until done (or ``max_steps``); per-episode metrics."""
    n = len(clip_index)
    alive = torch.ones(n, dtype=torch.bool)
    success = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n)
    sums = {k: torch.zeros(n) for k in ("joint_error", "mpjpe", "mpjpe_local")}
    limit = int(full_steps.max()) + 1 if max_steps is None else max_steps
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset(clip_index=clip_index, frame_index=0, ref_mask=True)
        for _ in range(limit):
            td = policy(td)
            td, td_next = env.step_and_maybe_reset(td)
            nxt = td.get("next")
            for k in sums:
                sums[k] += torch.where(alive, nxt.get(k).reshape(-1), torch.zeros(()))
            steps += alive.float()
            done = nxt.get("done").reshape(-1)
            reached_end = nxt.get("truncated").reshape(-1) & ~nxt.get("terminated").reshape(-1)
            success |= alive & reached_end
            alive &= ~done
            if not bool(alive.any()):
                break
            td = td_next
    per_step = steps.clamp_min(1)
    return {"success": success.float(), "cut": alive.float(), "episode_steps": steps,
            "joint_error_rad": sums["joint_error"] / per_step, "mpjpe_mm": sums["mpjpe"] / per_step,
            "mpjpe_local_mm": sums["mpjpe_local"] / per_step}


def metric_tables(episodes_metrics: dict, clip_index: np.ndarray, ids: list[str], split: dict[str, str],
            full_steps: np.ndarray, clip_s: np.ndarray, dt: float) -> tuple[dict, dict, dict]:
    """``(per_clip, overall, overall_by_split)`` from per-episode metrics."""
    m = dict(episodes_metrics)
    m["episode_s"] = m["episode_steps"] * dt
    m["full_episode_steps"] = torch.as_tensor(full_steps[clip_index], dtype=torch.float32)
    m["full_episode_s"] = m["full_episode_steps"] * dt
    m["clip_s"] = torch.as_tensor(clip_s[clip_index], dtype=torch.float32)
    m["success_rate"], m["cut_rate"] = m.pop("success"), m.pop("cut")

    def summary(sel: torch.Tensor) -> dict[str, float]:
        return {k: float(m[k][sel].mean()) for k in METRICS}

    per_clip = {}
    for c, clip_id in enumerate(ids):
        per_clip[clip_id] = {"split": split[clip_id], **summary(torch.as_tensor(clip_index == c))}
    overall = summary(torch.ones(len(clip_index), dtype=torch.bool))
    by_split = {}
    splits = np.array([split[ids[c]] for c in clip_index])
    for name in ("train", "held_out", "other"):
        sel = splits == name
        if sel.any() and not sel.all():
            by_split[name] = summary(torch.as_tensor(sel))
    return per_clip, overall, by_split


def clip_timing(env, ref_steps: int) -> tuple[np.ndarray, np.ndarray, float]:
    """``(full_episode_steps per clip, clip seconds per clip, control dt)`` of ``env``'s clips.

    An episode that reaches its clip's end lasts ``length - 1 - ref_steps`` steps (the env truncates
    ``ref_steps`` frames early, since the observation looks that far ahead).
    """
    base = getattr(env, "base_env", env)
    library = base.motion_library
    lengths = library.lengths.cpu().numpy().astype(np.int64)
    clip_s = library.duration(torch.arange(len(lengths))).cpu().numpy()
    return lengths - 1 - ref_steps, clip_s, float(base.control_dt)


def evaluate_episodes(env, policy, clip_index: np.ndarray, ids: list[str], split: dict[str, str], *,
                      ref_steps: int, max_steps: int | None) -> tuple[dict, dict, dict, float]:
    """Roll ``policy`` out in ``env`` (closed afterwards) and tabulate it: ``(per_clip, overall, by_split, dt)``.

    The one evaluation of ``eval`` and ``play``: :func:`rollout_episodes` then :func:`metric_tables`.
    """
    full_steps, clip_s, dt = clip_timing(env, ref_steps)
    try:
        metrics = rollout_episodes(env, policy, clip_index, max_steps, full_steps)
    finally:
        env.close()
    return (*metric_tables(metrics, clip_index, ids, split, full_steps, clip_s, dt), dt)


@torch.no_grad()
def record_episode(env, policy, *, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(agent_qpos [T, nq], reference_qpos [T, nq])`` of one episode of ``policy`` from the first frame of clip 0.

    ``env`` holds one humanoid; the episode stops after ``steps`` control steps or when it ends.
    """
    base = getattr(env, "base_env", env)
    td = env.reset(clip_index=np.array([0]), frame_index=0, ref_mask=True)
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


def write_media(agent: np.ndarray, reference: np.ndarray, out_dir: str | Path, *, stem: str, dt: float,
                label: str, frames_in_strip: int = 8) -> tuple[list[Path], str | None]:
    """Labelled film strip ``filmstrip_<stem>.png`` and video ``clip_<stem>.mp4`` (GIF without ffmpeg).

    Returns ``(files, note)``; ``note`` says why the video is a GIF, else ``None``.
    """
    from torchrl_mmppo.envs.render import render_filmstrip, render_video

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    strip = out_dir / f"filmstrip_{stem}.png"
    render_filmstrip(agent, reference, strip, n_frames=frames_in_strip, dt=dt, label=label)
    files = [strip]
    try:
        import imageio_ffmpeg  # noqa: F401

        ext = ".mp4"
    except ImportError:
        ext = ".gif"
    files.append(Path(render_video(agent, reference, out_dir / f"clip_{stem}{ext}")))
    note = None if ext == ".mp4" else "the clip is a GIF: install imageio-ffmpeg (torchrl-mmppo[video]) for MP4"
    return files, note
