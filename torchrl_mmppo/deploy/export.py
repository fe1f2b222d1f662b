"""Export a trained stage's policy as TorchScript or ONNX, with a ``policy.json`` describing its inputs.

:func:`export_policy` loads a stage checkpoint (student, or the DAgger network with its LoRA merged
into the base weights by :func:`~torchrl_mmppo.modules.merge_lora`, so no adapter layer is left),
folds the frozen observation normaliser and the reference-residual action transform around the
network (:class:`~torchrl_mmppo.deploy.policy.DeployedPolicy`) and writes into ``out``:

- ``policy.pt`` (``torch.jit.trace``; load with ``torch.jit.load``, also from C++ libtorch) or
  ``policy.onnx`` (``torch.onnx.export``, opset 18; any ONNX runtime), each holding a copy of
  ``policy.json``'s inputs (a TorchScript extra file / an ONNX metadata entry, ``policy_inputs.json``)
  against which :meth:`~torchrl_mmppo.deploy.runtime.ExportedPolicy.load` checks ``policy.json``;
- ``policy.json``: the inputs in order with dtype and shape (``"B"``: any batch size), every
  observation term with its key, offset, size and per-sample shape, the ``ref_mask`` rule, how to
  compute ``reference_action``, the output, the source checkpoint, the env settings ``play`` uses,
  and the largest difference between the export and the eager network on real env observations.

The inputs are FLAT per group (one float32 vector per sample for the observation, one for the
reference), not one tensor per term: a robot program fills two arrays in the documented order.

Example:
    >>> out = export_policy("runs/smoke", "exports/smoke", format="onnx")     # doctest: +SKIP
"""
from __future__ import annotations

import copy
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from torchrl_mmppo.deploy.policy import DeployedPolicy, InputLayout
from torchrl_mmppo.deploy.runtime import EMBEDDED_INPUTS, FORMATS, METADATA, ExportedPolicy, ExportError

__all__ = ["export_policy", "write_export", "find_checkpoint", "NETWORKS", "EVAL_SEED"]

logger = logging.getLogger(__name__)

NETWORKS = ("student", "dagger")
#: seed of the start states of ``eval`` (``training.evaluate.load_policy``), kept by ``play``
EVAL_SEED = 12345
PARITY_SAMPLES = 128

REF_MASK_RULE = (
    "bool per sample. True: the reference inputs are used. False: the sample has no reference; the "
    "network ignores ref_observation for it (MLP: the normalised reference terms are replaced by zeros "
    "and the mask is an extra 0/1 input; transformer: the reference tokens and their [SEP] are masked "
    "out of attention), so any finite values may be passed there. reference_action is still added."
)


def find_checkpoint(run: str | Path, stage: int | None = None) -> Path:
    """The latest checkpoint of ``stage`` (default: the last stage present) in a run folder, a stage
    folder (``.../stage2``) or a checkpoint file; :class:`ExportError` naming the problem otherwise.

    Example:
        >>> find_checkpoint("no/such/run")
        Traceback (most recent call last):
        ...
        torchrl_mmppo.deploy.runtime.ExportError: run 'no/such/run' does not exist: pass a run folder written by `python -m torchrl_mmppo train`
    """
    from torchrl_mmppo.training.checkpoint import CheckpointManager

    run = Path(run)
    if run.is_file():
        return run
    if not run.exists():
        raise ExportError(f"run {str(run)!r} does not exist: pass a run folder written by "
                          "`python -m torchrl_mmppo train`")
    if (run / "checkpoints").is_dir():
        latest = CheckpointManager(run / "checkpoints").latest()
        if latest is None:
            raise ExportError(f"{str(run / 'checkpoints')!r} holds no checkpoint (ckpt_*.pt): train the stage first")
        return latest
    present = [s for s in (1, 2) if CheckpointManager(run / f"stage{s}" / "checkpoints").latest() is not None]
    if not present:
        raise ExportError(f"run {str(run)!r} holds no checkpoint (ckpt_*.pt under stage1/checkpoints or "
                          "stage2/checkpoints): train it first, or pass the run folder itself")
    if stage is not None and stage not in present:
        raise ExportError(f"run {str(run)!r} has no stage-{stage} checkpoint (stages present: {present}); "
                          f"pass --stage {present[-1]}")
    return CheckpointManager(run / f"stage{stage or present[-1]}" / "checkpoints").latest()


def _policy_module(network):
    """The ``TensorDictModule`` of ``network`` that wraps its ``GaussianPolicyNet``."""
    from tensordict.nn import TensorDictModule

    from torchrl_mmppo.modules.builders import GaussianPolicyNet

    for m in network.modules():
        if isinstance(m, TensorDictModule) and isinstance(m.module, GaussianPolicyNet):
            return m
    raise ExportError(f"{type(network).__name__} holds no GaussianPolicyNet (built by make_actor): cannot export it")


def _normalizer_stats(env) -> dict[tuple[str, str], tuple[torch.Tensor, torch.Tensor]]:
    """``key -> (loc, scale)`` of the env's frozen normaliser, computed as ``ObservationNormalizer`` does."""
    from torchrl_mmppo.transforms.normalize import get_vecnorm

    vecnorm = get_vecnorm(env)
    if vecnorm._loc is None:
        raise ExportError("the checkpoint's observation normaliser has no statistics: the stage never collected data")
    stats = {}
    for key in vecnorm._loc.keys(True, True):
        loc, second = vecnorm._loc.get(key), vecnorm._var.get(key)
        var = torch.maximum(second, loc * loc) - loc.pow(2)
        stats[key] = (loc, var.sqrt().clamp_min(vecnorm.eps))
    return stats


def _without_adapters(backbone: nn.Module) -> nn.Module:
    """A copy of ``backbone`` with every (merged) ``LoRALinear`` replaced by its base ``nn.Linear``.

    A merged adapter computes ``base(x)`` already; swapping it for the base layer also drops its
    ``lora_A``/``lora_B`` from the exported module, which would otherwise carry them unused.
    """
    from torchrl_mmppo.modules.lora import LoRALinear

    backbone = copy.deepcopy(backbone)
    for name, module in list(backbone.named_modules()):
        if isinstance(module, LoRALinear):
            if not module.merged:
                raise ExportError(f"LoRA adapter {name!r} is not merged: call merge_lora(network) before exporting")
            parent, _, child = name.rpartition(".")
            setattr(backbone.get_submodule(parent) if parent else backbone, child, module.base)
    return backbone


def _deployed_policy(ckpt: str | Path, *, network: str = "student"):
    """``(DeployedPolicy in eval mode, eager TorchRL network, env with the frozen normaliser, checkpoint state)``.

    The env has one humanoid and the checkpoint's normaliser, frozen; the eager network is the
    student actor or the DAgger network (LoRA merged) the export computes.
    """
    from torchrl_mmppo.modules import make_dagger_network, merge_lora
    from torchrl_mmppo.training.checkpoint import CheckpointManager
    from torchrl_mmppo.training.components import make_env, make_networks
    from torchrl_mmppo.training.config import config_from_dict

    if network not in NETWORKS:
        raise ExportError(f"unknown network {network!r}: expected one of {list(NETWORKS)}")
    state = CheckpointManager.load(ckpt)
    cfg = config_from_dict(state["config"])
    scfg = cfg.stage(int(state["stage"]))
    env = make_env(scfg, seed=0, num_envs=1, normalizer_state=state["normalizer"], freeze_normalizer=True)
    actor, _ = make_networks(env, cfg.network)
    actor.load_state_dict(state["actor"])
    eager = actor
    if network == "dagger":
        if "dagger" not in state:
            raise ExportError(f"checkpoint {str(ckpt)!r} (stage {state['stage']}) has no DAgger network: "
                              "export --network student, or a stage-2 run trained with the teacher on")
        t = scfg.teacher
        eager = make_dagger_network(actor, r=t.lora_r, alpha=t.lora_alpha, dropout=t.lora_dropout)
        eager.load_state_dict(state["dagger"])
        merge_lora(eager)
    eager.eval()
    module = _policy_module(eager)
    backbone = module.module.backbone
    n_obs, n_ref = len(backbone.obs_shapes), len(backbone.ref_shapes)
    keys = [tuple(k) if isinstance(k, tuple) else k for k in module.in_keys]
    layout = InputLayout(
        observation=list(zip(keys[:n_obs], backbone.obs_shapes.values())),
        reference=list(zip(keys[n_obs:n_obs + n_ref], backbone.ref_shapes.values())),
        has_mask=backbone.has_mask,
        residual=scfg.env.action_mode == "reference_residual",
        action_dim=int(env.action_spec.shape[-1]),
    )
    if backbone.has_mask and keys[-1] != "ref_mask":
        raise ExportError(f"the network reads its mask from {keys[-1]!r}; the export expects 'ref_mask'")
    mode, scale = scfg.env.action_mode, scfg.env.action_scale
    offset = _action_mode(env).offset() if mode == "default_offset" else None
    policy = DeployedPolicy(_without_adapters(backbone), layout, _normalizer_stats(env),
                            residual_scale=scale if mode == "reference_residual" else None,
                            default_action=None if offset is None else offset.detach().cpu(),
                            offset_scale=scale if mode == "default_offset" else None)
    return policy.eval().requires_grad_(False), eager, env, state  # inference only: outputs need no graph


def _env_samples(env, n: int, *, steps_per_episode: int = 8) -> list:
    """``n`` raw observation TensorDicts ``[1]`` of the stage's env (one humanoid), each with its
    ``reference_action``: random start states, then steps with the reference action; the episodes
    alternate with and without reference."""
    base = env.base_env
    core = base.core
    samples, episode, td = [], 0, None
    while len(samples) < n:
        if td is None or len(samples) % steps_per_episode == 0:
            td = base.reset(ref_mask=episode % 2 == 0)
            episode += 1
        ref_action = torch.as_tensor(core.reference_action(1), dtype=torch.float32)
        kept = td.select("observation", "ref_observation", "privileged", "ref_mask", strict=False)
        samples.append(kept.clone().set("reference_action", ref_action))
        nxt = base.step(td.set("action", ref_action))["next"]
        td = None if bool(nxt["done"].any()) else nxt
    return samples


def _stack_inputs(samples: list, layout: InputLayout) -> list[torch.Tensor]:
    """The export's inputs (``layout.input_names`` order) from raw observation TensorDicts of :func:`_env_samples`."""
    from torchrl_mmppo.deploy.runtime import flatten_terms

    described = {d["name"]: d for d in layout.describe()}
    out = []
    for name in layout.input_names:
        if name in ("observation", "ref_observation"):
            out.append(torch.cat([flatten_terms(td, described[name]["terms"]) for td in samples]))
        else:
            out.append(torch.cat([td.get(name).reshape(len(td), -1).squeeze(-1) for td in samples]))
    return out


def _save_module(policy: DeployedPolicy, example: list[torch.Tensor], path: Path, fmt: str) -> None:
    """Trace / export ``policy`` to ``path``, with its inputs (``InputLayout.describe``) stored in the file."""
    names = policy.layout.input_names
    inputs = json.dumps(policy.layout.describe())
    if fmt == "torchscript":
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated upstream; libtorch still loads it
            traced = torch.jit.trace(policy, tuple(example), check_trace=False)
        traced.save(str(path), _extra_files={EMBEDDED_INPUTS: inputs})
        return
    try:
        import onnx
        import onnxscript  # noqa: F401
    except ImportError as err:
        raise ExportError(f"--format onnx needs the onnx and onnxscript packages ({err.name} is missing): "
                          "pip install 'torchrl-mmppo[onnx]', or use --format torchscript") from err
    batch = torch.export.Dim("B", min=1)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*axis name: B will not be used")  # every input shares B
        torch.onnx.export(policy, tuple(example), str(path), input_names=names, output_names=["action"],
                          dynamic_shapes=(tuple({0: batch} for _ in names),), opset_version=18, dynamo=True,
                          external_data=False, verbose=False)
    model = onnx.load(str(path))
    onnx.helper.set_model_props(model, {EMBEDDED_INPUTS: inputs})
    onnx.save(model, str(path))


def write_export(policy: DeployedPolicy, example: list[torch.Tensor], out: str | Path, *, format: str = "torchscript",
                 metadata: dict[str, Any] | None = None) -> Path:
    """Trace/export ``policy`` on ``example`` inputs into ``out`` and write ``policy.json``; returns its path.

    ``policy.json`` gets the format, the file, the inputs (:meth:`InputLayout.describe`) and the output,
    then the entries of ``metadata``. The batch size of ``example`` is not baked in.

    Example:
        >>> import tempfile, torch
        >>> from torchrl_mmppo.deploy import DeployedPolicy, ExportedPolicy, InputLayout
        >>> layout = InputLayout(observation=[(("observation", "q"), (3,))], action_dim=2)
        >>> policy = DeployedPolicy(torch.nn.Linear(3, 2), layout, None).eval()
        >>> out = tempfile.mkdtemp()
        >>> path = write_export(policy, [torch.randn(4, 3)], out)
        >>> x = torch.randn(7, 3)
        >>> torch.allclose(ExportedPolicy.load(out)(x), policy(x))
        True
    """
    if format not in FORMATS:
        raise ExportError(f"unknown format {format!r}: use --format torchscript or --format onnx")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _save_module(policy, example, out / FORMATS[format], format)
    layout = policy.layout
    meaning = "the env's action in [-1, 1] (actuator order), deterministic (the Gaussian mean"
    if layout.residual:
        meaning += f", as a residual: {policy.residual_scale} * mean + reference_action"
    elif policy.action_mode == "default_offset":
        meaning += f", as an offset: {policy.offset_scale} * mean + default_action"
    full = {"format": format, "file": FORMATS[format], "inputs": layout.describe(),
            "outputs": [{"name": "action", "dtype": "float32", "shape": ["B", layout.action_dim],
                         "meaning": meaning + "), clipped to [-1, 1]"}],
            "action": policy.describe_action(), **(metadata or {})}
    path = out / METADATA
    path.write_text(json.dumps(full, indent=2))
    return path


def _eval_settings(cfg, scfg) -> dict[str, Any]:
    """What ``eval RUN`` / ``render RUN`` of the source run default to, for ``play``."""
    from torchrl_mmppo.training.components import split_clips

    train, held_out = split_clips(scfg.env)
    return {"clips": train + held_out, "split": {**{c: "train" for c in train}, **{c: "held_out" for c in held_out}},
            "episodes": max(1, cfg.run.eval_episodes), "seed": EVAL_SEED, "render_clip": train[0],
            "render_steps": cfg.run.render_steps}


def _reference_action_doc(env) -> dict[str, Any]:
    walker = env.base_env.core.walker
    lo = walker.joint_range[walker.actuator_to_mocap, 0]
    hi = walker.joint_range[walker.actuator_to_mocap, 1]
    return {
        "meaning": "the action whose position targets are the reference pose of the NEXT frame (t + 1), "
                   "i.e. dm_control's cmu_pose_to_actuation; HumanoidMimicEnv: env.core.reference_action(1)",
        "formula": "clip((2 * q_ref[actuator_to_mocap] - (high + low)) / (high - low), -1, 1) with q_ref the "
                   "56 reference joint angles (mocap order, rad) of frame t + 1; with a reference, q_ref is the "
                   "first 56 entries of the raw ref_observation term 'joints' (K frames t+1..t+K)",
        "actuator_to_mocap": np.asarray(walker.actuator_to_mocap).tolist(),
        "low": lo.tolist(),
        "high": hi.tolist(),
    }


def export_policy(run: str | Path, out: str | Path, *, stage: int | None = None, format: str = "torchscript",
                  network: str = "student") -> Path:
    """Export the final policy of a run's stage into ``out``; returns the path of ``policy.json``.

    Args:
        run: a run folder, one of its stage folders, or a checkpoint file.
        out: the export folder (created).
        stage: 1 or 2 (default: the last stage present).
        format: ``"torchscript"`` or ``"onnx"``.
        network: ``"student"`` (the policy) or ``"dagger"`` (the DAgger network, LoRA merged).
    """
    if format not in FORMATS:
        raise ExportError(f"unknown format {format!r}: use --format torchscript or --format onnx")
    if network not in NETWORKS:
        raise ExportError(f"unknown network {network!r}: expected one of {list(NETWORKS)}")
    from torchrl_mmppo.training.checkpoint import CheckpointManager

    ckpt = find_checkpoint(run, stage)
    found = int(CheckpointManager.load(ckpt)["stage"])
    if stage is not None and found != stage:
        raise ExportError(f"{str(ckpt)!r} is a stage-{found} checkpoint, not stage {stage}: pass --stage {found}")
    from torchrl_mmppo.training.motion_data import check_checkpoint_motions, motion_record

    check_checkpoint_motions(ckpt)
    policy, eager, env, state = _deployed_policy(ckpt, network=network)
    layout = policy.layout
    samples = _env_samples(env, PARITY_SAMPLES)
    example = _stack_inputs(samples, layout)
    from torchrl_mmppo.training.config import config_from_dict

    cfg = config_from_dict(state["config"])
    scfg = cfg.stage(int(state["stage"]))
    e = scfg.env
    metadata: dict[str, Any] = {
        "network": network,
        "backbone": cfg.network.backbone,
        "actuators": "the 56 position actuators of dm_control's CMUHumanoidPositionControlledV2020; an action a "
                     "targets joint = low + (a + 1) / 2 * (high - low) (low/high under reference_action)",
        "observation_normalizer": "folded in: pass RAW observations (the env's values); the export computes "
                                  "(x - loc) / scale with the checkpoint's frozen statistics",
        "ref_mask": REF_MASK_RULE if layout.has_mask else "the network takes no ref_mask",
        "reference_action": _reference_action_doc(env) if layout.residual else None,
        "source": {"checkpoint": str(Path(ckpt).resolve()), "stage": int(state["stage"]),
                   "iteration": int(state["iteration"]), "frames": int(state["frames"])},
        "motions": motion_record([e]),
        "env": {"clips": e.clips, "motions": e.motions, "ref_steps": e.ref_steps, "history": e.history,
                "fixed_base": scfg.fixed_base,
                "no_ref_fraction": e.no_ref_fraction, "termination_error_threshold": e.termination_error_threshold,
                "reward_weights": dict(e.reward_weights), "nthread": e.nthread, "physics_profile": e.physics_profile,
                **dict(e.kwargs)},
        "eval": _eval_settings(cfg, scfg),
        "versions": {"torch": torch.__version__},
    }
    path = write_export(policy, example, out, format=format, metadata=metadata)
    full = json.loads(path.read_text())
    full["parity"] = _parity(Path(out), eager, env, samples, example)
    path.write_text(json.dumps(full, indent=2))
    env.close()
    return path


def _parity(out: Path, eager, env, samples: list, inputs: list[torch.Tensor]) -> dict[str, Any]:
    """Largest |export - eager TorchRL network| over real env observations (None without onnxruntime)."""
    expected = _eager_actions(eager, env, samples)
    n_ref = int(sum(bool(td["ref_mask"].all()) for td in samples))
    result = {"samples": len(samples), "with_reference": n_ref, "without_reference": len(samples) - n_ref}
    try:
        exported = ExportedPolicy.load(out)
    except ExportError as err:
        logger.warning("exported, but not checked against the eager network: %s", err)
        return {**result, "max_abs_diff": None, "note": str(err)}
    return {**result, "max_abs_diff": float((exported(*inputs) - expected).abs().max())}


@torch.no_grad()
def _eager_actions(eager, env, samples: list) -> torch.Tensor:
    """The actions the TRAINING stack takes on raw observations: the env's normaliser (``VecNormV2``,
    frozen) -> the TorchRL actor or DAgger network in deterministic mode -> the env's action mode
    (``ReferenceResidualAction``, ``DefaultOffsetAction`` or ``AbsoluteAction``) -> the env's clip to [-1, 1]."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_mmppo.transforms.normalize import get_vecnorm

    vecnorm = get_vecnorm(env)
    vecnorm.set_missing_tolerance(True)
    td = TensorDict.cat([s.clone() for s in samples])
    td = vecnorm._step(td, td.clone())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = eager(td)
    action = td.get(("dagger", "action")) if ("dagger", "action") in td.keys(True) else td.get("action")
    mode = _action_mode(env)
    if mode.mode == "reference_residual":
        action = mode.scale * action + td.get("reference_action")
    elif mode.mode == "default_offset":
        action = mode.scale * action + mode.offset().to(action)
    return action.clamp(-1.0, 1.0)


def _action_mode(env):
    """The env's :class:`~torchrl_mmppo.transforms.action_modes.ActionMode` transform (every run env has one)."""
    from torchrl_mmppo.transforms.action_modes import ActionMode

    modes = [t for t in env.transform if isinstance(t, ActionMode)]
    if len(modes) != 1:
        raise ExportError(f"the stage's env has {len(modes)} action-mode transforms, expected 1")
    return modes[0]
