"""The parts of one training stage, built from its config, and the one registry of its state.

:class:`StageParts` is the construction half of :class:`~torchrl_mmppo.training.trainer.StageTrainer`:
each ``_build_*`` turns one section of the stage config into TorchRL components (env and networks,
DAgger teacher, AMP, RND, symmetry, losses and optimisers, curriculum, collection) and registers
every stateful one with :meth:`StageParts._register`, under the key it has in a checkpoint.
``state_dict`` / ``load_state_dict``, the distributed parameter broadcast, the rank-sync check and the
divergence check read that one registry, so a new part is added in one place. Each rank's own
collection state (env, the collector's carried transition, the start curriculum) is saved beside it,
one entry per rank (:meth:`StageParts._collection_state`). The trainer keeps the loop and the update.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

from torchrl_mmppo.objectives.value import ReuseValueGAE
from torchrl_mmppo.training.checkpoint import CheckpointError
from torchrl_mmppo.training.collector import make_collector
from torchrl_mmppo.training.components import make_env, make_networks, weigh_normalizer_state
from torchrl_mmppo.training.config import config_to_dict
from torchrl_mmppo.training.precision import autocast_forward
from torchrl_mmppo.transforms.normalize import get_vecnorm, normalized_keys, normalized_mirror
from torchrl_mmppo.modules.dagger import DAggerInputCache, input_layer
from torchrl_mmppo.transforms.pack import PackTensors, RowGatherStorage

__all__ = ["StageParts"]


class StageParts:
    """Builds a stage's components from ``self.cfg`` / ``self.scfg`` and keeps the registry of its state.

    A mixin of :class:`~torchrl_mmppo.training.trainer.StageTrainer` (whose constructor sets ``cfg``,
    ``scfg``, ``stage``, ``seed``, ``device`` and ``ctx``, then calls :meth:`_build_parts`).

    Example:
        >>> from torchrl_mmppo.training.trainer import StageTrainer
        >>> issubclass(StageTrainer, StageParts)
        True
    """

    def _build_parts(self, init_state: dict | None) -> None:
        """Every part of the stage, in the order that fixes their random initialisation."""
        self._parts: dict[str, Any] = {}  # every stateful part, by its checkpoint key (see _register)
        self._synced: dict[str, torch.nn.Module] = {}  # the modules whose parameters rank 0 broadcasts
        self._build_env_and_networks(init_state)
        self._build_teacher()
        self._build_amp()
        self._build_rnd()
        if self.cfg.run.precision == "bf16":
            nets = [self.actor, self.critic] + ([self.dagger] if self.dagger is not None else [])
            autocast_forward(nets, self.device.type)
        self._build_symmetry()
        self._build_loss()
        self._build_curriculum()
        self._build_collection()

    def _register(self, name: str, part, *, synced: bool = False) -> None:
        """Add a stateful part: its state goes into every checkpoint under ``name`` (a module, an
        optimizer, a schedule or a ``torch.Generator``); ``synced`` modules start from rank 0's
        parameters and are compared by the rank-sync and divergence checks."""
        if name in self._parts:
            raise ValueError(f"two stateful parts named {name!r}")
        self._parts[name] = part
        if synced:
            self._synced[name] = part

    # ------------------------------------------------------------------ construction
    def _build_env_and_networks(self, init_state: dict | None) -> None:
        # mujoco.batch lives on the CPU; the warp backend steps on the run's device, so no frame leaves it
        self.env_device = self.device if self.scfg.env.backend == "warp" else torch.device("cpu")
        normalizer_state = None
        if init_state is not None:  # stage 1's statistics, weighed against this stage's data
            normalizer_state = weigh_normalizer_state(init_state["normalizer"], self.scfg.normalizer_handoff_weight)
        self.env = make_env(self.scfg, seed=self.seed, device=self.env_device, normalizer_state=normalizer_state)
        self.vecnorm = get_vecnorm(self.env)
        self.base_env = self.env.base_env
        self.actor, self.critic = make_networks(self.env, self.cfg.network)
        if init_state is not None:
            self._load_init(init_state)  # the trainer's: its errors name the --init-from checkpoint
        self.actor.to(self.device)
        self.critic.to(self.device)
        self._register("actor", self.actor, synced=True)
        self._register("critic", self.critic, synced=True)
        self._register("normalizer", self.vecnorm)

    def _build_teacher(self) -> None:
        t = self.scfg.teacher
        self.dagger = self.dagger_loss = self.dagger_optim = self.teacher_schedule = None
        if not t.enabled:
            return
        from torchrl_mmppo.modules import lora_parameters, make_dagger_network
        from torchrl_mmppo.objectives import DAggerLoRALoss
        from torchrl_mmppo.schedules import TeacherSchedule

        self.dagger = make_dagger_network(self.actor, r=t.lora_r, alpha=t.lora_alpha, dropout=t.lora_dropout)
        self.dagger.to(self.device)
        self.lora_params = list(lora_parameters(self.dagger))
        self.dagger_loss = DAggerLoRALoss(self.dagger, self.actor, teacher_coef=t.teacher_coef)
        self.dagger_optim = torch.optim.AdamW(self.lora_params, lr=t.teacher_lr, fused=True)
        self.teacher_schedule = TeacherSchedule.from_config(t)
        self._register("dagger", self.dagger, synced=True)
        self._register("dagger_optim", self.dagger_optim)
        self._register("dagger_loss", self.dagger_loss)
        self._register("teacher_schedule", self.teacher_schedule)

    def _build_amp(self) -> None:
        a = self.scfg.amp
        self.amp_loss = self.amp_optim = self.style = self.amp_replay = None
        if not a.enabled:
            return
        from torchrl_mmppo.modules import Discriminator
        from torchrl_mmppo.objectives import AMPLoss
        from torchrl_mmppo.transforms import StyleRewardTransform
        from torchrl_mmppo.transforms.amp_reward import AMPReplay

        feature_dim = self.env.observation_spec["amp_observation"].shape[-1]
        disc = Discriminator(feature_dim, hidden=a.hidden_sizes).to(self.device)
        self.discriminator = disc
        self.amp_loss = AMPLoss(disc, loss_type=a.loss_type, gradient_penalty_coeff=a.gradient_penalty_coeff)
        self.amp_optim = torch.optim.Adam(disc.parameters(), lr=a.lr)
        self.style = StyleRewardTransform(disc, loss_type=a.loss_type, mixing=a.mix, style_weight=a.style_weight,
                                          amp_reward_scale=a.reward_scale)
        self.amp_generator = torch.Generator().manual_seed(self.seed + 17)
        library = self.base_env.motion_library
        self.amp_replay = AMPReplay(lambda n: library.sample_amp_pairs(n, generator=self.amp_generator),
                                    generator=self.amp_generator)
        for name, part in (("discriminator", disc), ("amp_optim", self.amp_optim), ("amp_loss", self.amp_loss),
                           ("style", self.style), ("amp_generator", self.amp_generator)):
            self._register(name, part, synced=name == "discriminator")

    def _build_rnd(self) -> None:
        r = self.scfg.rnd
        self.rnd = None
        if not r.enabled:
            return
        from torchrl.modules import MLP

        from torchrl_mmppo.transforms import RNDTransform

        keys = [k for k in normalized_keys(self.env.observation_spec) if k[0] == "observation"]
        dim = sum(int(np.prod(self.env.observation_spec[k].shape[1:])) for k in keys)
        target = MLP(in_features=dim, out_features=64, num_cells=[128, 128])
        predictor = MLP(in_features=dim, out_features=64, num_cells=[128, 128])
        self.rnd = RNDTransform(
            target, predictor, in_keys=keys, weight=r.weight, final_weight=r.final_weight,
            weight_schedule=r.weight_schedule, final_step=r.schedule_steps,
            control_dt=float(self.base_env.control_dt), lr=r.lr,
        ).to(self.device)
        self._register("rnd", self.rnd, synced=True)
        self._register("rnd_optim", self.rnd.optimizer)

    def _build_symmetry(self) -> None:
        sym = self.scfg.symmetry
        self.mirror = self.mirror_normalized = self.augment = None
        if sym.augment or sym.mirror_loss_coeff > 0:
            self.mirror = self.base_env.mirror
            self.mirror_normalized = normalized_mirror(self.mirror, action_mode=self.scfg.env.action_mode)
        if sym.augment:
            from torchrl_mmppo.transforms import SymmetryAugment

            self.augment = SymmetryAugment(self.mirror_normalized)

    def _build_loss(self) -> None:
        from torchrl_mmppo.objectives import DAggerMMPPOLoss, MMPPOLoss
        from torchrl_mmppo.schedules import make_lr_schedule

        p, t, sym = self.scfg.ppo, self.scfg.teacher, self.scfg.symmetry
        self.params = [q for q in list(self.actor.parameters()) + list(self.critic.parameters()) if q.requires_grad]
        self.optim = torch.optim.Adam(self.params, lr=p.lr, fused=True)  # one kernel per step (PyTorch's fused CPU/CUDA Adam)
        kwargs = {"fixed": dict(lr=p.lr), "linear": dict(min_lr=p.min_lr), "cosine": dict(min_lr=p.min_lr),
                  "adaptive": dict(lr=p.lr, desired_kl=p.desired_kl, min_lr=p.min_lr, max_lr=p.max_lr,
                                decide=p.adaptive_decide)}[p.schedule]
        self.lr_schedule = make_lr_schedule(p.schedule, self.optim, total_iterations=self.scfg.iterations, **kwargs)
        mirror_kwargs = {}
        if sym.mirror_loss_coeff > 0:
            mirror_kwargs = dict(mirror_loss_coeff=sym.mirror_loss_coeff, mirror=self.mirror_normalized)
        self.loss = MMPPOLoss(
            self.actor,
            self.critic,
            dagger_network=self.dagger if t.enabled and t.teacher_coef_mode != "kl" else None,
            clip_epsilon=p.clip_epsilon,
            entropy_coeff=p.entropy_coeff,
            critic_coeff=p.critic_coeff,
            clip_value=p.clip_value,
            loss_critic_type=p.loss_critic_type,
            normalize_advantage=False,  # the trainer normalises over the whole batch (ppo.normalize_advantage)
            teacher_coef_mode=t.teacher_coef_mode,
            teacher_loss_coef=t.teacher_loss_coef if t.enabled else None,
            return_student_loc=self.dagger_loss is not None,  # read by the DAgger step
            return_behavior_kl=True,  # train/kl: the adaptive lr rule watches it, the report shows it
            **mirror_kwargs,
        )
        # the update's one call: every loss_* of its output sums into the mini-batch's loss
        self.objective = self.loss if self.dagger_loss is None else DAggerMMPPOLoss(self.loss, self.dagger_loss)
        # GAE reads the values stored at collection and runs the critic only on the next observations
        # that are not the following step's (after a reset and at the last step)
        self.gae = ReuseValueGAE(gamma=p.gamma, lmbda=p.lmbda, value_network=self.critic, vectorized=True,
                                 skip_existing=True)
        for name, part in (("optim", self.optim), ("loss", self.loss), ("lr_schedule", self.lr_schedule)):
            self._register(name, part)

    def _build_curriculum(self) -> None:
        c = self.scfg.curriculum
        self.curriculum = None
        if not c.enabled:
            return
        from torchrl_mmppo.training.curriculum import FailureCurriculum

        # per rank (its own batches): saved with the collection state, not in the registry
        self.curriculum = FailureCurriculum(self.base_env.num_start_frames.tolist(), bin_frames=c.bin_frames,
                                            lead_frames=c.lead_frames, uniform_mix=c.uniform_mix, decay=c.decay)

    def _build_collection(self) -> None:
        p = self.scfg.ppo
        self.frames_per_batch = self.scfg.env.num_envs * p.steps_per_env
        # the critic's values are stored at collection (as rsl_rl does) and read by GAE
        # no per-step host read on a device (training/collector.py): masked auto-reset, no trajectory ids
        self.collector = make_collector(
            self.env,
            TensorDictSequential(*[m for m in (self.actor, self.critic, self.dagger) if m is not None]),
            frames_per_batch=self.frames_per_batch,
            policy_device=self.device,
            env_device=self.env_device,
        )
        self._batches = iter(self.collector)
        self.replay_buffer = TensorDictReplayBuffer(
            storage=RowGatherStorage(self.frames_per_batch, device=self.device),
            sampler=SamplerWithoutReplacement(drop_last=True),
            batch_size=self.frames_per_batch // p.num_minibatches,
            # the batch laid out once: a mini-batch is one gather, and the actor's input (also the DAgger
            # network's) one contiguous block, taken as it is (no per-forward concatenation)
            transform=PackTensors(blocks=[list(self.actor.in_keys)]),
        )
        # the frozen half of the DAgger network's input layer, computed once per update instead of on
        # every mini-batch of every epoch (an MLP backbone; DAggerLoRALoss checks it before use)
        self.dagger_input_cache = None
        if self.dagger is not None and input_layer(self.dagger) is not None:
            self.dagger_input_cache = DAggerInputCache(self.dagger, chunk_size=self.replay_buffer.batch_size)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        state = {
            "iteration": self.iteration,
            "stage": self.stage,
            "frames": self.frames,
            "wall_time": self.wall_time,
            "config": config_to_dict(self.cfg),
        }
        for name, part in self._parts.items():
            state[name] = part.get_state() if isinstance(part, torch.Generator) else part.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self.wall_time = float(state["wall_time"])
        missing = [name for name in self._parts if name not in state]
        if missing:
            raise CheckpointError(f"the checkpoint lacks the state of {missing} (saved with other stage settings?)")
        for name, part in self._parts.items():
            if isinstance(part, torch.Generator):
                part.set_state(state[name])
            else:
                part.load_state_dict(state[name])

    def _collection_state(self) -> dict[str, Any]:
        """This rank's episodes in flight: env state, the collector's carried transition, the curriculum."""
        # TorchRL's collector has no public accessor for the transition it carries between batches
        # (the observation the next action is computed from, episode return and step count)
        carrier = self.collector._carrier
        state = {"env": self.base_env.state_dict(), "carrier": carrier.to_dict(),
                 "carrier_batch_size": list(carrier.batch_size)}
        if self.curriculum is not None:
            state["curriculum"] = self.curriculum.state_dict()
        return state

    def _load_collection_state(self, state: dict[str, Any]) -> None:
        self.base_env.load_state_dict(state["env"])
        carrier = TensorDict.from_dict(state["carrier"], batch_size=state["carrier_batch_size"])
        carrier = carrier.exclude("collector")  # trajectory ids of checkpoints saved before track_traj_ids=False
        self.collector._carrier = carrier.to(self.collector._carrier.device) if self.collector._carrier.device else carrier
        if self.curriculum is not None:
            self.curriculum.load_state_dict(state["curriculum"])
            self.base_env.start_weights = self.curriculum.weights()
