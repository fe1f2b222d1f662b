"""Cost of one PPO learning update: TorchRL ClipPPOLoss, MMPPOLoss variants and rsl_rl's PPO.

Every variant learns from the SAME synthetic rollout (``num_envs x num_steps`` frames with the
humanoid's observation layout, see :func:`observation_layout`) with the same sizes: a 2x256 ELU MLP
actor (state-independent Gaussian scale) and critic, ``epochs x mini_batches`` Adam steps and the
trainer's PPO defaults (clip 0.2, clipped squared-error value loss, entropy coefficient 0, grad-norm
clip 1.0, gamma 0.95, lambda 0.95) with a fixed learning rate. One "update" is what a trainer does
between two collections and is timed as a whole:

* GAE over the rollout, with whole-batch advantage normalisation, is INCLUDED in every variant (TorchRL's :class:`~torchrl.objectives.value.GAE`, which evaluates the
  critic on the rollout; rsl_rl's ``PPO.compute_returns``, which reuses the values stored at
  collection and evaluates only the last observation);
* then ``epochs`` passes over ``mini_batches`` shuffled mini-batches (TorchRL: a
  ``TensorDictReplayBuffer`` with ``SamplerWithoutReplacement``; rsl_rl: its ``RolloutStorage``
  generator), each a forward, backward, clip and optimizer step.

Collection itself (the actor's actions, log-probs and, for MMPPO, the DAgger network's outputs) is
done once before timing and is not part of the update.

Variants:

* ``clip_ppo`` (a): TorchRL's ``ClipPPOLoss`` with plain TorchRL MLP modules on the concatenated
  observation (what a TorchRL user writes);
* ``clip_ppo_mm_nets``: the same loss on this library's ``make_actor``/``make_critic`` MLP networks
  (separates network cost from loss cost);
* ``mmppo_no_imitation`` (b): ``MMPPOLoss`` with the imitation term off;
* ``mmppo_full`` (c): ``MMPPOLoss`` with imitation on every mini-batch plus a ``DAggerLoRALoss`` step
  (own AdamW) on every mini-batch, DAgger network = ``make_dagger_network`` of the MLP actor;
* ``mmppo_full_transformer`` (d): (c) with the MMTransformer CPU preset for actor, critic and DAgger;
* ``mmppo_full_transformer_paper`` (opt-in; ``_bf16`` too): (c) with the ``"paper"`` preset (d_model 256, 2 layers,
  8 heads, one token per term), compared with the reference implementation's cost at that size;
* ``mmppo_full_transformer_paper_group`` (opt-in; ``_bf16`` too): the same sizes with one token per
  observation group (``"paper_group"``: ``[CLS] obs [SEP] ref [SEP]``), the reference's token layout;
* ``rsl_rl`` (e): rsl_rl 5.5.1 ``PPO.compute_returns`` + ``PPO.update`` with ``MLPModel`` actor and
  critic and a ``RolloutStorage``;
* ``mmppo_full_bf16`` / ``rsl_rl_bf16``: (c) and (e) with bf16 autocast (the trainer's
  ``run.precision=bf16`` path; rsl_rl's ``use_mixed_precision=True``), compared with each other.
* ``mmppo_full_no_input_cache`` / ``mmppo_full_lazy_storage``: (c) without one of its two latest
  changes (the DAgger network's input layer on every mini-batch; TorchRL's ``LazyTensorStorage``
  gather), so each is measured against its absence in the same rounds.

Run ``python benchmarks/bench_update.py --json benchmarks/results/bench_update.json``; ``--quick``
shrinks everything for a seconds-long smoke run. Timings: ``warmup`` untimed updates per variant,
then ``repeats`` timed rounds in which every variant runs one update in turn (so a change of machine
load hits all variants alike); reported is the median per variant, all under the same
``torch.set_num_threads(threads)``.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import (  # noqa: E402
    format_table,
    interleaved_times,
    load_average,
    machine_info,
    report,
    set_threads,
    synchronized,
)
from torchrl_mmppo.training.config import PPOConfig, RunConfig, TeacherConfig  # noqa: E402

VARIANTS = (
    "clip_ppo",
    "clip_ppo_mm_nets",
    "mmppo_no_imitation",
    "mmppo_full",
    "mmppo_full_transformer",
    "rsl_rl",
    "mmppo_full_bf16",
    "rsl_rl_bf16",
    "mmppo_full_no_input_cache",
    "mmppo_full_lazy_storage",
)
RATIOS = {
    "mmppo_full_vs_rsl_rl": ("mmppo_full", "rsl_rl"),
    "mmppo_full_vs_clip_ppo": ("mmppo_full", "clip_ppo"),
    "mmppo_no_imitation_vs_clip_ppo": ("mmppo_no_imitation", "clip_ppo"),
    "clip_ppo_vs_rsl_rl": ("clip_ppo", "rsl_rl"),
    "clip_ppo_mm_nets_vs_clip_ppo": ("clip_ppo_mm_nets", "clip_ppo"),
    "mmppo_full_transformer_vs_mmppo_full": ("mmppo_full_transformer", "mmppo_full"),
    "mmppo_full_bf16_vs_rsl_rl_bf16": ("mmppo_full_bf16", "rsl_rl_bf16"),
    "mmppo_full_bf16_vs_mmppo_full": ("mmppo_full_bf16", "mmppo_full"),
    # each of the two changes of issue 17's second round against its absence, in the same rounds
    "mmppo_full_vs_no_input_cache": ("mmppo_full", "mmppo_full_no_input_cache"),
    "mmppo_full_vs_lazy_storage": ("mmppo_full", "mmppo_full_lazy_storage"),
}
TARGETS = {"mmppo_full_vs_rsl_rl": 1.35, "mmppo_full_vs_clip_ppo": 1.35, "mmppo_no_imitation_vs_clip_ppo": 1.02,
           "mmppo_full_bf16_vs_rsl_rl_bf16": 1.5}
#: Ratios whose target is a lower bound (how many times faster than the reference).
TARGETS_MIN = {f"reference_paper_vs_{name}": 3.0 for name in (
    "mmppo_full_transformer_paper", "mmppo_full_transformer_paper_bf16",
    "mmppo_full_transformer_paper_group", "mmppo_full_transformer_paper_group_bf16")}
#: Opt-in (``--variants ...``): minutes per update on 2 cores, so not in the default run.
EXTRA_VARIANTS = ("mmppo_full_transformer_paper", "mmppo_full_transformer_paper_bf16",
                  "mmppo_full_transformer_paper_group", "mmppo_full_transformer_paper_group_bf16")
#: The published reference implementation's full DAgger-MMPPO update with its published transformer
#: (d_model 256, 2 layers, 8 heads), measured on this 2-core machine: seconds per 1k frames.
REFERENCE_PAPER_S_PER_1K = 19.0


_PPO = PPOConfig()
_TEACHER = TeacherConfig()


@dataclasses.dataclass
class BenchConfig:
    """Sizes and hyper-parameters shared by every variant.

    The PPO and teacher hyper-parameters default to the trainer's (``PPOConfig`` and
    ``TeacherConfig`` of :mod:`torchrl_mmppo.training.config`), except the learning-rate schedule,
    fixed here in every variant (the TorchRL baseline has no adaptive rule). ``threads`` defaults to
    the trainer's ``run.num_threads`` (1: on 2 cores a second torch thread competes with the physics
    pool and with any other process, and a single stalled thread holds up every parallel region;
    measured, the worst of 7 updates took 40x the median with 2 threads on a lightly loaded machine).
    """

    num_envs: int = 64
    num_steps: int = 64
    epochs: int = _PPO.num_epochs
    mini_batches: int = _PPO.num_minibatches
    hidden: tuple[int, ...] = (256, 256)
    action_dim: int = 56
    lr: float = _PPO.lr
    teacher_lr: float = _TEACHER.teacher_lr
    teacher_coef: float = _TEACHER.teacher_coef
    teacher_loss_coef: float = _TEACHER.teacher_loss_coef
    teacher_coef_mode: str = _TEACHER.teacher_coef_mode
    lora_r: int = _TEACHER.lora_r
    lora_alpha: float = _TEACHER.lora_alpha
    lora_dropout: float = _TEACHER.lora_dropout
    transformer: str = "cpu"
    clip_epsilon: float = _PPO.clip_epsilon
    entropy_coef: float = _PPO.entropy_coeff
    value_coef: float = _PPO.critic_coeff
    max_grad_norm: float = _PPO.max_grad_norm
    gamma: float = _PPO.gamma
    lam: float = _PPO.lmbda
    done_probability: float = 0.01
    no_ref_fraction: float = 0.1
    threads: int = RunConfig().num_threads or 1
    warmup: int = 2
    repeats: int = 7
    transformer_warmup: int = 1
    transformer_repeats: int = 3
    layout: str = "auto"
    seed: int = 0
    device: str = "cpu"

    @property
    def frames(self) -> int:
        return self.num_envs * self.num_steps

    @classmethod
    def quick(cls) -> BenchConfig:
        """A seconds-long configuration for smoke tests (numbers are meaningless)."""
        return cls(num_envs=4, num_steps=8, epochs=1, mini_batches=2, hidden=(32, 32), threads=1,
                   warmup=0, repeats=1, transformer_warmup=0, transformer_repeats=1, layout="synthetic")


# HumanoidMimicEnv's default observation terms (56 joints, K=5 reference frames flattened into the
# last dim, history 1): 190 observation, 390 reference and 279 privileged features. Used with
# ``--layout synthetic`` or when the env cannot be built; ``--layout env`` reads the env's spec.
_OBS_TERMS = {"joint_pos": 56, "joint_vel": 56, "root_height": 1, "gravity": 3, "root_lin_vel": 3,
              "root_ang_vel": 3, "end_effectors": 12, "prev_action": 56}
SYNTHETIC_LAYOUT = {
    "observation": dict(_OBS_TERMS),
    "ref_observation": {"joints": 5 * 56, "root_pos": 5 * 3, "root_quat": 5 * 4, "appendages": 5 * 15},
    "privileged": {**_OBS_TERMS, "actuator_activation": 56, "body_heights": 31, "tracking_error": 1,
                   "clip_phase": 1},
}


def observation_layout(kind: str) -> tuple[dict[str, dict[str, int]], str]:
    """The (group -> term -> dim) layout of the observations, and where it came from.

    ``"env"`` reads it from ``HumanoidMimicEnv``'s observation spec; ``"synthetic"`` uses
    :data:`SYNTHETIC_LAYOUT`; ``"auto"`` tries the env and falls back to the synthetic layout.
    """
    if kind not in ("auto", "env", "synthetic"):
        raise ValueError(f"layout must be 'auto', 'env' or 'synthetic', got {kind!r}")
    if kind == "synthetic":
        return copy.deepcopy(SYNTHETIC_LAYOUT), "synthetic"
    try:
        from torchrl_mmppo.envs import HumanoidMimicEnv

        env = HumanoidMimicEnv(num_envs=1)
    except (ImportError, AttributeError, TypeError) as err:
        if kind == "env":
            raise
        return copy.deepcopy(SYNTHETIC_LAYOUT), f"synthetic (env unavailable: {type(err).__name__})"
    spec = env.observation_spec
    layout = {}
    for group in ("observation", "ref_observation", "privileged"):
        if group in spec.keys():
            layout[group] = {term: int(sub.shape[-1] if len(sub.shape) == 2 else sub.shape[-2:].numel())
                             for term, sub in spec[group].items()}
    env.close()
    return layout, "HumanoidMimicEnv"


def make_rollout(cfg: BenchConfig, layout: dict[str, dict[str, int]]):
    """A synthetic rollout TensorDict ``[num_envs, num_steps]`` with the contract's keys.

    Observations are standard normal; rewards uniform; ``done`` with probability
    ``done_probability`` (a quarter of them truncations); ``ref_mask`` False for
    ``no_ref_fraction`` of the samples. As in a collector's rollout, the next observation of a
    step is the observation of the following step, except after a done (the final observation of
    the episode, then a reset) and at the last step. :func:`flatten_rollout` turns it into the
    flat layout of the plain TorchRL and rsl_rl networks.
    """
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(cfg.seed)

    def groups(steps: int) -> TensorDict:
        shape = (cfg.num_envs, steps)
        td = TensorDict(batch_size=shape)
        for group, terms in layout.items():
            for term, dim in terms.items():
                td[group, term] = torch.randn(*shape, dim, generator=g)
        td["ref_mask"] = torch.rand(shape, generator=g) >= cfg.no_ref_fraction
        if "ref_observation" in layout:
            td["ref_observation"].apply_(lambda x: x * td["ref_mask"].unsqueeze(-1))
        return td

    T = cfg.num_steps
    shape = (cfg.num_envs, T)
    states = groups(T + 1)
    final = groups(T)
    done = torch.rand(*shape, 1, generator=g) < cfg.done_probability
    truncated = done & (torch.rand(*shape, 1, generator=g) < 0.25)

    def after_done(x, y):
        d = done.reshape(*shape, *([1] * (x.ndim - 2)))
        return torch.where(d, y, x)

    td = states[:, :T].clone()
    nxt = states[:, 1:].apply(after_done, final)
    nxt["reward"] = torch.rand(*shape, 1, generator=g)
    nxt["done"] = done
    nxt["terminated"] = done & ~truncated
    nxt["truncated"] = truncated
    td["next"] = nxt
    td["done"] = torch.zeros(*shape, 1, dtype=torch.bool)
    td["terminated"] = torch.zeros(*shape, 1, dtype=torch.bool)
    return td


def _critic_groups(layout) -> tuple[str, ...]:
    """The critic's observation groups, as ``make_critic`` chooses them by default."""
    return ("privileged",) if "privileged" in layout else ("observation",)


def flatten_rollout(rollout, layout):
    """The rollout with its observation groups replaced by two flat inputs (also under "next").

    ``("flat", "policy")``: observation and reference terms concatenated (the actor's input);
    ``("flat", "critic")``: the critic's groups (privileged, as ``make_critic`` defaults) and the
    reference terms. The structured groups are dropped, so a flat variant moves no more data
    through its mini-batches than it uses.
    """
    groups = [g for g in ("observation", "ref_observation", "privileged") if g in layout]
    ref = list(layout.get("ref_observation", {}))

    def flat(td):
        policy = [td["observation", t] for t in layout["observation"]] + [td["ref_observation", t] for t in ref]
        critic = [td[g, t] for g in _critic_groups(layout) for t in layout[g]]
        critic += [td["ref_observation", t] for t in ref]
        out = td.exclude(*groups, "ref_mask", "next")
        out["flat", "policy"] = torch.cat(policy, -1)
        out["flat", "critic"] = torch.cat(critic, -1)
        return out

    out = flat(rollout)
    out["next"] = flat(rollout["next"]).update(rollout["next"].exclude(*groups, "ref_mask"))
    return out


def flat_dims(layout) -> tuple[int, int]:
    """Input sizes of the flat actor and critic."""
    ref = sum(layout.get("ref_observation", {}).values())
    critic = sum(sum(layout[g].values()) for g in _critic_groups(layout))
    return sum(layout["observation"].values()) + ref, critic + ref


# ---------------------------------------------------------------------------------------------
# TorchRL-side helpers


def _plain_torchrl_networks(cfg: BenchConfig, layout):
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

    d_policy, d_critic = flat_dims(layout)
    body = nn.Sequential(
        MLP(in_features=d_policy, out_features=cfg.action_dim, num_cells=list(cfg.hidden),
            activation_class=nn.ELU),
        AddStateIndependentNormalScale(cfg.action_dim, scale_lb=1e-3),
    )
    actor = ProbabilisticActor(
        TensorDictModule(body, in_keys=[("flat", "policy")], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True,
    )
    critic = ValueOperator(
        MLP(in_features=d_critic, out_features=1, num_cells=list(cfg.hidden), activation_class=nn.ELU),
        in_keys=[("flat", "critic")],
    )
    return actor, critic


def _collect(actor, rollout, *extras: Callable | None):
    """Emulate collection: the behaviour policy's action, log-prob (and the extra modules' outputs:
    the critic's values and the DAgger network's outputs for MMPPO, as the trainer's collector)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(rollout)
        for extra in extras:
            if extra is not None:
                extra(rollout)
    return rollout


def _torchrl_update_fn(cfg: BenchConfig, rollout, gae, step: Callable, *, pack: bool = False, order=(),
                       prepare: Callable | None = None, row_gather: bool = True):
    """GAE once, then ``epochs x mini_batches`` calls of ``step(mini_batch)``.

    The mini-batch buffer receives the rollout without its "next" entries (GAE consumed them), so
    every TorchRL variant gathers only what its losses read. ``pack``: the buffer lays the batch
    out as one matrix (:class:`~torchrl_mmppo.transforms.PackTensors`, as the trainer does), so a
    mini-batch is one gather; ``order``: the keys it packs first (the actor's ``in_keys``: the
    actor's and the DAgger network's input is then a view of the mini-batch, not a concatenation).
    ``prepare(batch)``: once per update after GAE, returns a function that completes each mini-batch
    (the full MMPPO variants: the DAgger network's input layer computed once, as the trainer does).
    """
    buffer = _buffer(cfg, pack, order, row_gather=row_gather)

    def update():
        with torch.no_grad():
            data = gae(rollout).exclude("next").reshape(-1)
        buffer.empty()
        buffer.extend(data)
        complete = prepare(data) if prepare is not None else None
        for _ in range(cfg.epochs):
            for mini_batch in buffer:
                step(mini_batch if complete is None else complete(mini_batch))

    return update


def _buffer(cfg: BenchConfig, pack: bool, order=(), *, row_gather: bool = True):
    from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer

    from torchrl_mmppo.transforms import PackTensors, RowGatherStorage

    # the trainer's buffer, or TorchRL's storage as it comes
    storage = RowGatherStorage if pack and row_gather else LazyTensorStorage
    return TensorDictReplayBuffer(
        storage=storage(cfg.frames, device=cfg.device),
        sampler=SamplerWithoutReplacement(),
        batch_size=cfg.frames // cfg.mini_batches,
        transform=PackTensors(blocks=[order] if order else ()) if pack else None,
    )


def _gae(cfg, critic, *, reuse_values: bool = False):
    """TorchRL's GAE, or (``reuse_values``) the trainer's :class:`ReuseValueGAE`: it reads the
    values stored at collection (``skip_existing=True``) and runs the critic only on the next
    observations that are not the following step's (after a done, and at the last step)."""
    from torchrl.objectives.value import GAE

    from torchrl_mmppo.objectives import ReuseValueGAE

    if reuse_values:
        return ReuseValueGAE(gamma=cfg.gamma, lmbda=cfg.lam, value_network=critic, average_gae=True,
                             skip_existing=True)
    return GAE(gamma=cfg.gamma, lmbda=cfg.lam, value_network=critic, average_gae=True, deactivate_vmap=True)


def _ppo_step(loss_module, optimizer, params, cfg) -> Callable:
    def step(mini_batch):
        out = loss_module(mini_batch)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        optimizer.step()

    return step


def _clip_ppo_loss(cfg, actor, critic):
    from torchrl.objectives import ClipPPOLoss

    return ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef,
                       critic_coeff=cfg.value_coef, loss_critic_type="l2", clip_value=True,
                       normalize_advantage=False)


def build_clip_ppo(cfg: BenchConfig, layout, rollout):
    """(a) TorchRL ClipPPOLoss with plain TorchRL MLP modules."""
    torch.manual_seed(cfg.seed)
    actor, critic = _plain_torchrl_networks(cfg, layout)
    rollout = _collect(actor, flatten_rollout(rollout, layout))
    loss_module = _clip_ppo_loss(cfg, actor, critic)
    params = list(loss_module.parameters())
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    return _torchrl_update_fn(cfg, rollout, _gae(cfg, critic), _ppo_step(loss_module, optimizer, params, cfg))


def _mm_networks(cfg: BenchConfig, rollout, backbone: str):
    """make_actor / make_critic (defaults: the critic reads the privileged and reference terms) over
    the rollout's terms; the same inputs as the flat networks of the baselines, plus the mask."""
    from torchrl.data import Bounded, Categorical, Composite, Unbounded

    from torchrl_mmppo.modules import make_actor, make_critic

    groups = {}
    for group in ("observation", "ref_observation", "privileged"):
        if group in rollout.keys():
            groups[group] = Composite(
                {term: Unbounded(shape=rollout[group, term].shape[2:]) for term in rollout[group].keys()},
                shape=(),
            )
    obs_spec = Composite(groups, ref_mask=Categorical(2, shape=(), dtype=torch.bool))
    action_spec = Bounded(-1.0, 1.0, shape=(cfg.action_dim,))
    kwargs = {"backbone": backbone, "hidden_sizes": cfg.hidden, "activation_class": nn.ELU}
    if backbone == "transformer":
        kwargs["transformer"] = cfg.transformer
    actor = make_actor(obs_spec, action_spec, **kwargs)
    critic = make_critic(obs_spec, **kwargs)
    return actor, critic


def build_clip_ppo_mm_nets(cfg: BenchConfig, layout, rollout):
    """ClipPPOLoss on this library's make_actor / make_critic MLP networks."""
    torch.manual_seed(cfg.seed)
    actor, critic = _mm_networks(cfg, rollout, "mlp")
    rollout = _collect(actor, rollout.clone())
    loss_module = _clip_ppo_loss(cfg, actor, critic)
    params = list(loss_module.parameters())
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    return _torchrl_update_fn(cfg, rollout, _gae(cfg, critic), _ppo_step(loss_module, optimizer, params, cfg))


def _mmppo_parts(cfg: BenchConfig, rollout, *, backbone: str, imitation: bool, bf16: bool = False,
                 input_cache: bool = True) -> dict:
    """Networks, losses, optimisers, collected rollout, GAE and mini-batch steps of an MMPPO variant.

    ``ppo_step`` is the MMPPOLoss step alone; ``full_step`` (imitation variants) is the trainer's
    stage-2 mini-batch: MMPPOLoss with ``return_student_loc=True``, DAggerLoRALoss on that student
    mean (no second student pass), one backward of the summed losses (disjoint parameters), then
    each optimiser clips and steps its own parameters.
    """
    from torchrl_mmppo.modules import DAggerInputCache, lora_parameters, make_dagger_network
    from torchrl_mmppo.modules.dagger import input_layer
    from torchrl_mmppo.objectives import DAggerLoRALoss, MMPPOLoss
    from torchrl_mmppo.training.precision import autocast_forward

    torch.manual_seed(cfg.seed)
    actor, critic = _mm_networks(cfg, rollout, backbone)
    dagger = None
    if imitation:
        dagger = make_dagger_network(actor, r=cfg.lora_r, alpha=cfg.lora_alpha, dropout=cfg.lora_dropout)
    if bf16:  # the trainer's run.precision=bf16 path: network forwards under bf16 autocast
        autocast_forward([m for m in (actor, critic, dagger) if m is not None], torch.device(cfg.device).type)
    loss_module = MMPPOLoss(
        actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef,
        critic_coeff=cfg.value_coef, loss_critic_type="l2", clip_value=True, normalize_advantage=False,
        teacher_coef_mode=cfg.teacher_coef_mode, teacher_loss_coef=cfg.teacher_loss_coef if imitation else None,
        return_student_loc=imitation,
    )
    params = [p for p in loss_module.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    parts = {
        "actor": actor, "critic": critic, "dagger": dagger, "loss": loss_module,
        "rollout": _collect(actor, rollout.clone(), critic, dagger), "gae": _gae(cfg, critic, reuse_values=True),
        "ppo_step": _ppo_step(loss_module, optimizer, params, cfg),
    }
    if imitation:
        dagger_loss = DAggerLoRALoss(dagger, actor, teacher_coef=cfg.teacher_coef)
        dagger_params = list(lora_parameters(dagger))
        dagger_optimizer = torch.optim.AdamW(dagger_params, lr=cfg.teacher_lr)

        def full_step(mini_batch):
            out = loss_module(mini_batch)
            loss = sum(v for k, v in out.items() if k.startswith("loss_"))
            loss = loss + dagger_loss(mini_batch.set("student_loc", out["student_loc"]))["loss_dagger"]
            optimizer.zero_grad(set_to_none=True)
            dagger_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            nn.utils.clip_grad_norm_(dagger_params, cfg.max_grad_norm)
            optimizer.step()
            dagger_optimizer.step()

        parts["full_step"] = full_step
        parts["prepare"] = None
        if input_cache and input_layer(dagger) is not None:  # an MLP backbone: the trainer's DAggerInputCache
            cache = DAggerInputCache(dagger, chunk_size=cfg.frames // cfg.mini_batches)
            key = dagger_loss.tensor_keys.input_base

            def prepare(batch):
                with torch.no_grad():
                    input_base = cache.compute(batch)
                return lambda mini_batch: mini_batch.set(key, input_base.index_select(0, mini_batch.get("index")))

            parts["prepare"] = prepare
    return parts


def _build_mmppo(cfg: BenchConfig, rollout, *, backbone: str, imitation: bool, bf16: bool = False,
                 input_cache: bool = True, row_gather: bool = True):
    parts = _mmppo_parts(cfg, rollout, backbone=backbone, imitation=imitation, bf16=bf16, input_cache=input_cache)
    step = parts["full_step"] if imitation else parts["ppo_step"]
    return _torchrl_update_fn(cfg, parts["rollout"], parts["gae"], step, pack=True, order=parts["actor"].in_keys,
                              prepare=parts.get("prepare"), row_gather=row_gather)


def breakdown(cfg: BenchConfig, layout, rollout, repeats: int = 10) -> dict:
    """Where the time of the full MMPPO update (c) goes: milliseconds per mini-batch of each piece.

    Each piece is timed on one fixed mini-batch (best of ``repeats``): the mini-batch gather from
    the replay buffer, the MMPPOLoss step alone (forward, backward, clip, Adam), the full stage-2
    step (the same plus the DAggerLoRALoss term, its share of the joint backward, clip and AdamW),
    the DAgger network's forward with gradient, without the input cache (a part of the full step),
    and, once per update, GAE and the DAgger network's input layer over the batch (``input_cache``;
    the full step reads the mini-batch's rows of it). ``dagger_share_ms`` = full step - MMPPOLoss
    step. ``share_of_update`` projects each piece onto one update (``epochs x mini_batches``
    mini-batch pieces plus the per-update ones).
    """
    import time

    parts = _mmppo_parts(cfg, rollout, backbone="mlp", imitation=True)
    dagger = parts["dagger"]
    with torch.no_grad():
        data = parts["gae"](parts["rollout"]).exclude("next").reshape(-1)
    buffer = _buffer(cfg, pack=True, order=parts["actor"].in_keys)
    buffer.extend(data)
    mini_batch = buffer.sample()
    complete = parts["prepare"](data)
    full_batch = complete(mini_batch.copy())
    parts["full_step"](full_batch.copy())  # the loss checks the cache on its first batch of this shape

    per_update_pieces = ("gae", "input_cache")
    pieces = {
        "gather_mini_batch": lambda: buffer.sample(),
        "mmppo_loss_step": lambda: parts["ppo_step"](mini_batch),
        "full_step": lambda: parts["full_step"](full_batch.copy()),
        "dagger_network_forward": lambda: dagger.get_dist_params(mini_batch.select(*dagger.in_keys)),
        "gae": lambda: _no_grad_call(parts["gae"], parts["rollout"]),
        "input_cache": lambda: parts["prepare"](data),
    }
    ms = {}
    for name, fn in pieces.items():
        fn = synchronized(fn, cfg.device)
        fn()
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - start)
        ms[name] = best * 1000.0
    ms["dagger_share"] = ms["full_step"] - ms["mmppo_loss_step"]
    steps = cfg.epochs * cfg.mini_batches
    per_update = {name: (v if name in per_update_pieces else v * steps) for name, v in ms.items()}
    total = sum(per_update[k] for k in ("gather_mini_batch", "full_step", *per_update_pieces))
    return {
        "ms_per_mini_batch": {k: v for k, v in ms.items() if k not in per_update_pieces},
        "gae_ms_per_update": ms["gae"],
        "input_cache_ms_per_update": ms["input_cache"],
        "share_of_update": {k: v / total for k, v in per_update.items()},
        "projected_update_s": total / 1000.0,
        "mini_batch_size": cfg.frames // cfg.mini_batches,
        "note": "mmppo_loss_step, dagger_share and dagger_network_forward are parts of full_step",
    }


def _no_grad_call(fn, *args):
    with torch.no_grad():
        return fn(*args)


def build_mmppo_no_imitation(cfg, layout, rollout):
    """(b) MMPPOLoss with the imitation term off (teacher_coef=None)."""
    return _build_mmppo(cfg, rollout, backbone="mlp", imitation=False)


def build_mmppo_full(cfg, layout, rollout):
    """(c) MMPPOLoss with imitation + DAggerLoRALoss step, MLP networks."""
    return _build_mmppo(cfg, rollout, backbone="mlp", imitation=True)


def build_mmppo_full_transformer(cfg, layout, rollout):
    """(d) (c) with the MMTransformer CPU preset."""
    return _build_mmppo(cfg, rollout, backbone="transformer", imitation=True)


def build_mmppo_full_transformer_paper(cfg, layout, rollout, bf16: bool = False, preset: str = "paper"):
    """(c) with the published transformer (``"paper"`` preset, d_model 256, one token per term)."""
    return _build_mmppo(dataclasses.replace(cfg, transformer=preset), rollout, backbone="transformer",
                        imitation=True, bf16=bf16)


def build_mmppo_full_transformer_paper_bf16(cfg, layout, rollout):
    """The paper-preset update with bf16 autocast (``run.precision=bf16``)."""
    return build_mmppo_full_transformer_paper(cfg, layout, rollout, bf16=True)


def build_mmppo_full_transformer_paper_group(cfg, layout, rollout, bf16: bool = False):
    """The paper's sizes with one token per observation group (``"paper_group"``: ``[CLS] obs [SEP] ref
    [SEP]``), the token layout whose cost the reference implementation's recorded update matches."""
    return build_mmppo_full_transformer_paper(cfg, layout, rollout, bf16=bf16, preset="paper_group")


def build_mmppo_full_transformer_paper_group_bf16(cfg, layout, rollout):
    """``"paper_group"`` with bf16 autocast."""
    return build_mmppo_full_transformer_paper_group(cfg, layout, rollout, bf16=True)


def build_mmppo_full_no_input_cache(cfg, layout, rollout):
    """(c) computing the DAgger network's input layer on every mini-batch (no DAggerInputCache)."""
    return _build_mmppo(cfg, rollout, backbone="mlp", imitation=True, input_cache=False)


def build_mmppo_full_lazy_storage(cfg, layout, rollout):
    """(c) gathering mini-batches with TorchRL's LazyTensorStorage (``td[index]``) instead of RowGatherStorage."""
    return _build_mmppo(cfg, rollout, backbone="mlp", imitation=True, row_gather=False)


def build_mmppo_full_bf16(cfg, layout, rollout):
    """(c) with bf16 autocast on the network forwards (the trainer's ``run.precision=bf16``)."""
    return _build_mmppo(cfg, rollout, backbone="mlp", imitation=True, bf16=True)


# ---------------------------------------------------------------------------------------------
# rsl_rl


def build_rsl_rl(cfg: BenchConfig, layout, rollout, bf16: bool = False):
    """(e) rsl_rl 5.5.1: MLPModel actor/critic, RolloutStorage, PPO.compute_returns + PPO.update."""
    from tensordict import TensorDict
    from rsl_rl.algorithms import PPO
    from rsl_rl.models import MLPModel
    from rsl_rl.storage import RolloutStorage

    torch.manual_seed(cfg.seed)

    def obs_at(td, t):
        return TensorDict({"policy": td["flat", "policy"][:, t], "critic": td["flat", "critic"][:, t]},
                          batch_size=[cfg.num_envs])

    rollout = flatten_rollout(rollout, layout)
    obs0 = obs_at(rollout, 0)
    obs_groups = {"actor": ["policy"], "critic": ["critic"]}
    actor = MLPModel(obs0, obs_groups, "actor", cfg.action_dim, hidden_dims=cfg.hidden, activation="elu",
                     distribution_cfg={"class_name": "GaussianDistribution", "init_std": 1.0,
                                       "std_type": "log"})
    critic = MLPModel(obs0, obs_groups, "critic", 1, hidden_dims=cfg.hidden, activation="elu")
    storage = RolloutStorage("rl", cfg.num_envs, cfg.num_steps, obs0, [cfg.action_dim], device=cfg.device)
    alg = PPO(actor, critic, storage, num_learning_epochs=cfg.epochs, num_mini_batches=cfg.mini_batches,
              clip_param=cfg.clip_epsilon, gamma=cfg.gamma, lam=cfg.lam, value_loss_coef=cfg.value_coef,
              entropy_coef=cfg.entropy_coef, learning_rate=cfg.lr, max_grad_norm=cfg.max_grad_norm,
              use_clipped_value_loss=True, schedule="fixed", normalize_advantage_per_mini_batch=False,
              use_mixed_precision=bf16, device=cfg.device)
    alg.train_mode()
    with torch.no_grad():
        for t in range(cfg.num_steps):
            alg.act(obs_at(rollout, t))
            nxt = rollout["next"]
            alg.process_env_step(obs_at(nxt, t), nxt["reward"][:, t, 0], nxt["done"][:, t, 0],
                                 {"time_outs": nxt["truncated"][:, t, 0].float()})
    last_obs = obs_at(rollout["next"], cfg.num_steps - 1)

    def update():
        with torch.no_grad():
            alg.compute_returns(last_obs)
        alg.update()

    return update


def build_rsl_rl_bf16(cfg, layout, rollout):
    """(e) with rsl_rl's ``use_mixed_precision=True`` (bf16 autocast around its forward and losses)."""
    return build_rsl_rl(cfg, layout, rollout, bf16=True)


BUILDERS = {
    "clip_ppo": build_clip_ppo,
    "clip_ppo_mm_nets": build_clip_ppo_mm_nets,
    "mmppo_no_imitation": build_mmppo_no_imitation,
    "mmppo_full": build_mmppo_full,
    "mmppo_full_transformer": build_mmppo_full_transformer,
    "mmppo_full_transformer_paper": build_mmppo_full_transformer_paper,
    "mmppo_full_transformer_paper_bf16": build_mmppo_full_transformer_paper_bf16,
    "mmppo_full_transformer_paper_group": build_mmppo_full_transformer_paper_group,
    "mmppo_full_transformer_paper_group_bf16": build_mmppo_full_transformer_paper_group_bf16,
    "rsl_rl": build_rsl_rl,
    "mmppo_full_bf16": build_mmppo_full_bf16,
    "mmppo_full_no_input_cache": build_mmppo_full_no_input_cache,
    "mmppo_full_lazy_storage": build_mmppo_full_lazy_storage,
    "rsl_rl_bf16": build_rsl_rl_bf16,
}


def run(cfg: BenchConfig, variants=VARIANTS, *, with_breakdown: bool = False) -> dict:
    """Build and time each variant (and optionally the :func:`breakdown`); return the JSON payload."""
    unknown = set(variants) - set(BUILDERS)
    if unknown:
        raise ValueError(f"unknown variants {sorted(unknown)}; valid: {list(BUILDERS)}")
    load_start = load_average()
    threads = set_threads(cfg.threads)
    layout, layout_source = observation_layout(cfg.layout)
    rollout = make_rollout(cfg, layout).to(cfg.device)
    updates, errors = {}, {}
    for name in variants:
        try:
            with torch.device(cfg.device):  # every network, optimiser state and buffer on the device
                updates[name] = synchronized(BUILDERS[name](cfg, layout, rollout), cfg.device)
        except ImportError as err:  # an optional dependency (rsl_rl) or a module not built yet
            errors[name] = f"{type(err).__name__}: {err}"

    def pick(name, regular, transformer):
        return transformer if "transformer" in name else regular

    raw = interleaved_times(
        updates,
        warmup={n: pick(n, cfg.warmup, cfg.transformer_warmup) for n in updates},
        repeats={n: pick(n, cfg.repeats, cfg.transformer_repeats) for n in updates},
    )
    seconds = {name: stats["median_s"] / cfg.frames * 1000.0 for name, stats in raw.items()}
    with torch.device(cfg.device):
        profile = breakdown(cfg, layout, rollout) if with_breakdown else None
    ratios = {key: seconds[a] / seconds[b] for key, (a, b) in RATIOS.items() if a in seconds and b in seconds}
    # the same ratios of each variant's fastest round: on a machine whose rounds vary, the least disturbed
    fastest = {key: raw[a]["min_s"] / raw[b]["min_s"] for key, (a, b) in RATIOS.items() if a in raw and b in raw}
    for name in EXTRA_VARIANTS:  # how many times faster than the reference
        if name in seconds:
            ratios[f"reference_paper_vs_{name}"] = REFERENCE_PAPER_S_PER_1K / seconds[name]
    d_policy, d_critic = flat_dims(layout)
    config = dataclasses.asdict(cfg)
    config.update(frames=cfg.frames, threads_used=threads, layout_source=layout_source,
                  actor_input_dim=d_policy, critic_input_dim=d_critic, gae="included (once per update)",
                  lr_schedule="fixed", optimizer="Adam (DAgger: AdamW)")
    return {
        "seconds_per_1k_frames": seconds,
        "ratios": ratios,
        "ratios_fastest_rounds": fastest,
        "targets": {**{k: {"max": v, "met": ratios[k] <= v} for k, v in TARGETS.items() if k in ratios},
                    **{k: {"min": v, "met": ratios[k] >= v} for k, v in TARGETS_MIN.items() if k in ratios}},
        "update_seconds": raw,
        "unavailable": errors,
        "breakdown_mmppo_full": profile,
        "machine": machine_info(load_start),
        "config": config,
    }


def format_result(result: dict) -> str:
    seconds = result["seconds_per_1k_frames"]
    rows = []
    for name in VARIANTS + EXTRA_VARIANTS:
        if name in seconds:
            stats = result["update_seconds"][name]
            rows.append([name, seconds[name], stats["median_s"], stats["min_s"], stats["max_s"]])
        elif name in result.get("unavailable", {}):
            rows.append([name, "n/a", result["unavailable"][name][:60], "", ""])
    lines = [format_table(["variant", "s / 1k frames", "update s (median)", "min", "max"], rows), ""]
    def target(k):
        return f"<= {TARGETS[k]}" if k in TARGETS else (f">= {TARGETS_MIN[k]}" if k in TARGETS_MIN else "")

    fastest = result.get("ratios_fastest_rounds", {})
    ratio_rows = [[k, v, fastest.get(k, ""), target(k)] for k, v in result["ratios"].items()]
    lines.append(format_table(["ratio", "value (medians)", "fastest rounds", "target"], ratio_rows))
    profile = result.get("breakdown_mmppo_full")
    if profile:
        rows = [[k, v, profile["share_of_update"].get(k, "")] for k, v in profile["ms_per_mini_batch"].items()]
        rows.append(["gae (once per update)", profile["gae_ms_per_update"], profile["share_of_update"]["gae"]])
        rows.append(["input_cache (once per update)", profile["input_cache_ms_per_update"],
                     profile["share_of_update"]["input_cache"]])
        lines += ["", format_table(["mmppo_full piece", "ms", "share of update"], rows),
                  f"(projected update {profile['projected_update_s']:.3f} s; {profile['note']})"]
    m = result["machine"]
    lines.append(f"\n{m['cpu']}, {m['cpu_count']} cores, torch threads {m['torch_threads']}, "
                 f"load {m['load_average_1_5_15']}, frames/update {result['config']['frames']}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the results to this JSON file")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repeat (smoke test)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS + EXTRA_VARIANTS)
    parser.add_argument("--threads", type=int, default=None, help="torch threads for all variants")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--warmup", type=int, default=None)
    parser.add_argument("--layout", choices=("auto", "env", "synthetic"), default=None)
    parser.add_argument("--device", default=None, help="cpu (default) or cuda: rollout, networks and updates on it")
    parser.add_argument("--breakdown", action=argparse.BooleanOptionalAction, default=True,
                        help="also time the pieces of the full MMPPO update per mini-batch (default on)")
    args = parser.parse_args(argv)
    cfg = BenchConfig.quick() if args.quick else BenchConfig()
    for field in ("threads", "repeats", "warmup", "layout", "device"):
        if getattr(args, field) is not None:
            setattr(cfg, field, getattr(args, field))
    if torch.device(cfg.device).type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {cfg.device}: torch {torch.__version__} sees no CUDA GPU")
    result = run(cfg, args.variants, with_breakdown=args.breakdown)
    return report(result, args.json, format_result(result))


if __name__ == "__main__":
    main()
