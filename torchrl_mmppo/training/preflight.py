"""What a run's configuration needs from this machine and from the motion data, checked before anything is written.

:meth:`~torchrl_mmppo.training.config.TrainConfig.validate` checks each value on its own. What needs
the clip library or the machine is checked here, by :func:`check_run_inputs`, which ``train`` runs for
a new run and for ``--resume`` before the run folder is touched (so a corrected retry on the same
``--out`` is a new run, not "a folder that already holds one"):

* ``env.clips`` / ``env.eval_clips``: known clip ids, no repeats, at least one clip left to train on;
* ``env.ref_steps`` (with ``env.kwargs.min_steps``): some training clip is long enough to start an
  episode in;
* ``env.kwargs``: arguments the env takes;
* ``run.device``: CUDA only where torch sees a GPU; ``env.backend=warp``: its extra installed and a
  device it runs on.

Every problem raises :class:`~torchrl_mmppo.training.overrides.ConfigError` naming the key, its value
and the fix.

Example:
    >>> from torchrl_mmppo.training.config import make_config
    >>> check_run_inputs(make_config("smoke"), [1, 2])
    >>> try:
    ...     check_run_inputs(make_config("smoke", overrides=["env.eval_clips=[CMU_999_99]"]), [1, 2])
    ... except ConfigError as err:
    ...     print(str(err).split(";")[0])
    stage1.env.eval_clips=['CMU_999_99']: unknown clip id(s) ['CMU_999_99']
"""
from __future__ import annotations

import dataclasses
import inspect

import torch

from torchrl_mmppo.training.components import split_clips
from torchrl_mmppo.training.overrides import ConfigError

__all__ = ["check_run_inputs", "check_device"]

_CLIPS_HELP = "python -m torchrl_mmppo clips lists the ids"


def check_run_inputs(cfg, stages) -> None:
    """Check ``run.device`` and the env settings of every stage in ``stages`` against the machine and the data.

    Raises :class:`ConfigError` naming the key (``stage1.env.eval_clips``, ``run.device``, ...) and the fix.
    """
    check_device(cfg.run.device)
    checked = []
    for s in stages:
        env = cfg.stage(s).env
        if env in checked:  # the same settings (a key set for both stages): one check, named for the first
            continue
        checked.append(env)
        _check_backend(env.backend, cfg.run.device, f"stage{s}.env.backend")
        _check_clips(env, f"stage{s}.env")


def check_device(device: str) -> None:
    """``run.device``: ``"cuda"`` needs a GPU that torch sees (``"cpu"`` and ``"auto"`` run anywhere).

    Example:
        >>> check_device("auto")
    """
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            f"run.device='cuda': torch sees no CUDA GPU on this machine (torch {torch.__version__}, "
            "torch.cuda.is_available() is False): set run.device=cpu, or run.device=auto to use a GPU only "
            "where there is one"
        )


def _check_backend(backend: str, device: str, key: str) -> None:
    if backend != "warp":
        return
    from torchrl_mmppo.envs.physics import backend_class

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        backend_class(backend)
        from torchrl_mmppo.envs.physics.warp import warp_device

        warp_device(device)
    except (ImportError, ValueError) as err:
        raise ConfigError(f"{key}='warp' on device {device!r}: {err}") from None


def _check_clips(env, path: str) -> None:
    for name in ("clips", "eval_clips"):
        ids = getattr(env, name)
        if ids is not None and not ids:
            raise ConfigError(f"{path}.{name}=[]: name at least one clip, or leave it unset ({_CLIPS_HELP})")
        repeated = sorted({c for c in ids or [] if list(ids).count(c) > 1})
        if repeated:
            raise ConfigError(f"{path}.{name}={ids}: {repeated} appear more than once; name each clip once")
    try:
        train, held_out = split_clips(env)  # the lookup the env uses
    except (OSError, ValueError) as err:  # env.motions names a missing or bad file
        raise ConfigError(f"{path} (motions={env.motions!r}, clips, eval_clips): {err}") from None
    except KeyError:
        for name in ("clips", "eval_clips"):  # which key: each one's ids alone
            ids = getattr(env, name)
            if not ids:
                continue
            try:
                split_clips(dataclasses.replace(env, clips=list(ids), eval_clips=None))
            except KeyError as err:
                raise ConfigError(f"{path}.{name}={ids}: {err.args[0]} ({_CLIPS_HELP})") from None
        raise
    if not train:
        source = (f"every clip of {path}.clips" if env.clips is not None else "every bundled clip" if env.motions is None
                  else "every clip of the library")
        raise ConfigError(
            f"{path}.eval_clips holds out {source} ({len(held_out)} clips), leaving none to train on: "
            f"keep at least one out of {path}.eval_clips, or name the training clips in {path}.clips ({_CLIPS_HELP})"
        )
    _check_env_kwargs(env, path)
    _check_clip_lengths(env, path, train)


def _check_env_kwargs(env, path: str) -> None:
    from torchrl_mmppo.envs.mimic_task import MimicTask

    taken = set(inspect.signature(MimicTask).parameters) - {"self", "num_envs", "clips", "motion_library"}
    unknown = sorted(set(env.kwargs) - taken)
    if unknown:
        raise ConfigError(f"{path}.kwargs={env.kwargs}: the env takes no argument(s) {unknown}; it takes {sorted(taken)}")


def _check_clip_lengths(env, path: str, train: list[str]) -> None:
    """An episode starts at a frame with ``ref_steps`` reference frames and ``min_steps`` steps after it
    (``MimicTask``): some training clip must be longer than that."""
    from torchrl_mmppo.envs.mimic_task import MimicTask
    from torchrl_mmppo.training.motion_data import run_library

    try:
        lengths = dict(zip(train, run_library(env.motions, clips=train).lengths.tolist()))  # the env's own library
    except (KeyError, ValueError, TypeError) as err:
        raise ConfigError(f"{path}.clips={env.clips}: {err.args[0] if err.args else err} ({_CLIPS_HELP})") from None
    min_steps = env.kwargs.get("min_steps", inspect.signature(MimicTask).parameters["min_steps"].default)
    need = env.ref_steps + min_steps
    if max(lengths.values()) <= need:
        raise ConfigError(
            f"{path}.ref_steps={env.ref_steps}: no training clip is longer than ref_steps + min_steps = {need} "
            f"frames (min_steps={min_steps}), so no episode can start; the longest is {max(lengths.values())} "
            f"frames: lower {path}.ref_steps (or {path}.kwargs.min_steps), or train on longer clips"
        )
