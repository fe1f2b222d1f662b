"""One training stage of DAgger-MMPPO, wired from TorchRL components.

Data flows one way (ARCHITECTURE.md): ``HumanoidMimicEnv`` (+ ``VecNormV2`` observation
normalisation) -> TorchRL ``Collector`` (policy: the student actor and the critic, plus in stage 2 the
DAgger network writing ``("dagger", ...)``) -> optional RND intrinsic reward and AMP style reward on
the batch -> ``ReuseValueGAE`` (TorchRL's GAE on the values stored at collection) -> whole-batch
advantage normalisation -> ``TensorDictReplayBuffer(LazyTensorStorage, SamplerWithoutReplacement,
PackTensors)`` mini-batches (one gather each) -> optional ``SymmetryAugment`` ->
``MMPPOLoss`` (+ ``DAggerLoRALoss`` with its own AdamW on the LoRA parameters, ``AMPLoss``, the RND
predictor) -> optimisers with gradient clipping -> schedules (``TeacherSchedule.apply`` every
iteration, the learning-rate schedule).

Stage 1 (``fixed_base=True``, teacher off) is plain PPO. Stage 2 starts the student actor AND the
critic from stage 1's weights (copied; the critic's value of the fixed-base task is a better start
than a random one, and GAE re-fits it within a few iterations) and the observation normaliser from
stage 1's statistics; the DAgger network is ``make_dagger_network(stage-1 actor)``.

Resumable exactly. Every ``run.checkpoint_interval`` iterations the stage writes a checkpoint with
every weight, optimiser, normaliser, schedule, counter and RNG state, and each rank's collection
state: the env's (physics state incl. MuJoCo's solver warm start, clip and frame, reference mask,
previous action, history, its RNG), the collector's in-flight transition (the observation the next
action is computed from, episode return and step counters) and the start curriculum. Episodes run
through checkpoints untouched, so a run resumed from one continues exactly as the uninterrupted
run does, and the checkpoint schedule does not change the training.

Curriculum (``curriculum.*`` of the stage): a :class:`~torchrl_mmppo.training.curriculum.FailureCurriculum`
updated from every collected batch sets the env's start weights (where the policy falls, episodes
start more often), and the termination threshold can start looser and tighten linearly to
``env.termination_error_threshold`` over ``curriculum.termination_iterations`` iterations.

Multi-process (``torchrun``): each rank collects with its own seed; parameters are broadcast from
rank 0 at the start, every optimiser's gradients are averaged every mini-batch, the adaptive-LR KL is
averaged, normaliser statistics are averaged after each collection, and only rank 0 writes. At the
end of the stage the ranks check that their parameters are bit-identical.

Example:
    >>> from torchrl_mmppo.training import make_config, StageTrainer
    >>> cfg = make_config("smoke")
    >>> trainer = StageTrainer(cfg, stage=1, directory="runs/example/stage1")   # doctest: +SKIP
    >>> summary = trainer.train()                                                # doctest: +SKIP
"""
from __future__ import annotations

import math
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

from torchrl_mmppo._quiet import quiet_storage_init
from torchrl_mmppo.objectives.value import ReuseValueGAE
from torchrl_mmppo.training.checkpoint import CheckpointError, CheckpointManager, rng_state, set_rng_state
from torchrl_mmppo.training.components import make_env, make_networks
from torchrl_mmppo.training.config import TrainConfig, config_to_dict
from torchrl_mmppo.training.distributed import DistContext
from torchrl_mmppo.training.precision import autocast_forward
from torchrl_mmppo.training.report import MetricsLogger
from torchrl_mmppo.training.threads import learner_threads, torch_threads
from torchrl_mmppo.transforms.normalize import (
    get_vecnorm,
    normalized_keys,
    normalized_mirror,
    symmetrize_vecnorm,
    sync_vecnorm,
)
from torchrl_mmppo.transforms.pack import PackTensors

__all__ = ["StageTrainer", "RunError", "DivergenceError", "seed_everything", "find_stage_checkpoint"]


class RunError(RuntimeError):
    """A run-level problem: a missing or incompatible ``--init-from``, a bad ``--resume`` folder."""


class DivergenceError(RunError):
    """Training diverged: a non-finite loss, gradient norm or parameter (nothing of it was checkpointed)."""


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def find_stage_checkpoint(path: str | Path, stage: int = 1, what: str = "--init-from") -> Path:
    """The latest checkpoint of ``stage`` under ``path`` (a run folder, a stage folder or a checkpoint file).

    ``what`` names the argument in the error message.
    """
    path = Path(path)
    if path.is_file():
        return path
    candidates = [path / f"stage{stage}" / "checkpoints", path / "checkpoints"]
    for folder in candidates:
        latest = CheckpointManager(folder).latest()
        if latest is not None:
            return latest
    if not path.exists():
        raise RunError(f"{what} {str(path)!r} does not exist")
    raise RunError(
        f"{what} {str(path)!r}: no stage-{stage} checkpoint found (looked for ckpt_*.pt in "
        + " and ".join(repr(str(c)) for c in candidates) + ")"
    )


def _clock(seconds: float) -> str:
    """``m:ss`` (or ``h:mm:ss``) of a duration, e.g. the estimated time left."""
    m, sec = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


# every loss term of the update's objective, in the order they are summed, and the metric each is logged as
_LOSS_TERMS = {
    "loss_objective": "loss/objective",
    "loss_critic": "loss/critic",
    "loss_entropy": None,
    "loss_imitation": None,  # logged without its coefficient, as "imitation"
    "loss_mirror": "loss/mirror",
    "loss_dagger": "loss/dagger",
}


def _mean(values: list) -> float:
    """Mean of floats and/or 0-d tensors, as a float."""
    return float(sum(values) / len(values)) if values else float("nan")


class StageTrainer:
    """Trains one stage (1: fixed base, PPO; 2: DAgger-MMPPO) and writes its stage folder.

    The folder gets ``checkpoints/``, ``metrics.csv``, ``csv/`` and ``tensorboard/`` (rank 0 only).

    Args:
        cfg: the whole (validated) :class:`~torchrl_mmppo.training.config.TrainConfig`.
        stage: 1 or 2.
        directory: the stage folder.
        ctx: the process's :class:`~torchrl_mmppo.training.distributed.DistContext` (default: single process).
        init_from: stage 2: a stage-1 checkpoint, stage folder or run folder (required when the teacher is on).
        resume: continue from the latest checkpoint in ``directory/checkpoints``.

    Example:
        >>> import tempfile
        >>> from torchrl_mmppo.training import make_config
        >>> cfg = make_config("smoke", overrides=["stage1.iterations=1"])
        >>> trainer = StageTrainer(cfg, stage=1, directory=tempfile.mkdtemp())
        >>> metrics = trainer.train()
        >>> trainer.close()
        >>> (trainer.directory / "metrics.csv").exists()
        True
    """

    def __init__(self, cfg: TrainConfig, stage: int, directory: str | Path, *, ctx: DistContext | None = None,
                 init_from: str | Path | None = None, resume: bool = False):
        self.cfg = cfg
        self.stage = stage
        self.scfg = cfg.stage(stage)
        self.directory = Path(directory)
        self.ctx = ctx if ctx is not None else DistContext.single(cfg.run.device)
        self.device = self.ctx.device
        run = cfg.run
        if run.num_threads is not None:
            torch.set_num_threads(run.num_threads)
        self.update_threads = learner_threads(run.update_threads, self.ctx.world_size)
        self.seed = run.seed + 1000 * self.ctx.rank + 100 * stage
        seed_everything(self.seed)
        self.checkpoints = CheckpointManager(self.directory / "checkpoints", keep=run.keep_checkpoints)

        init_state = None
        if init_from is not None:
            ckpt = find_stage_checkpoint(init_from, stage=1)
            init_state = CheckpointManager.load(ckpt)
            if init_state.get("stage") != 1:
                raise RunError(f"init_from {str(init_from)!r}: {str(ckpt)!r} is a stage-{init_state.get('stage')} "
                               "checkpoint; stage 2 starts from a stage-1 checkpoint")
            self.init_from = ckpt
        else:
            self.init_from = None
        if self.scfg.teacher.enabled and init_state is None:
            raise RunError(
                f"stage {stage} trains with the DAgger teacher (stage{stage}.teacher.enabled=true), which is built "
                "from a stage-1 actor: pass --init-from RUN (a run folder with stage1/checkpoints) or run both stages"
            )

        p = self.scfg.ppo
        # mujoco.batch lives on the CPU; the warp backend steps on the run's device, so no frame leaves it
        env_device = self.device if self.scfg.env.backend == "warp" else torch.device("cpu")
        self.env = make_env(self.scfg, seed=self.seed, device=env_device,
                            normalizer_state=None if init_state is None else init_state["normalizer"])
        self.vecnorm = get_vecnorm(self.env)
        self.base_env = self.env.base_env
        self.actor, self.critic = make_networks(self.env, cfg.network)
        if init_state is not None:
            self._load_init(init_state)
        self.actor.to(self.device)
        self.critic.to(self.device)

        self._build_teacher()
        self._build_amp()
        self._build_rnd()
        if run.precision == "bf16":
            nets = [self.actor, self.critic] + ([self.dagger] if self.dagger is not None else [])
            autocast_forward(nets, self.device.type)

        sym = self.scfg.symmetry
        self.mirror = self.mirror_normalized = None
        if sym.augment or sym.mirror_loss_coeff > 0:
            self.mirror = self.base_env.mirror
            self.mirror_normalized = normalized_mirror(self.mirror, residual_actions=self.scfg.env.residual_actions)
        self.augment = None
        if sym.augment:
            from torchrl_mmppo.transforms import SymmetryAugment

            self.augment = SymmetryAugment(self.mirror_normalized)
        self._build_loss()
        self.curriculum = self._build_curriculum()

        self.frames_per_batch = self.scfg.env.num_envs * p.steps_per_env
        # the critic's values are stored at collection (as rsl_rl does) and read by GAE
        policy = TensorDictSequential(*[m for m in (self.actor, self.critic, self.dagger) if m is not None])
        self.policy = policy
        self.collector = Collector(
            self.env,
            policy,
            frames_per_batch=self.frames_per_batch,
            total_frames=-1,
            policy_device=self.device,
            storing_device=self.device,
            env_device=env_device,
            auto_register_policy_transforms=False,
        )
        self._batches = iter(self.collector)
        self.replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(self.frames_per_batch, device=self.device),
            sampler=SamplerWithoutReplacement(drop_last=True),
            batch_size=self.frames_per_batch // p.num_minibatches,
            transform=PackTensors(),  # the batch laid out once as one matrix: a mini-batch is one gather
        )

        self.iteration = 0
        self.frames = 0
        self.wall_time = 0.0
        self.ctx.broadcast_parameters(self._synced_modules())
        if resume:
            self._resume()

    # ------------------------------------------------------------------ construction
    def _load_init(self, state: dict) -> None:
        for name, module in (("actor", self.actor), ("critic", self.critic)):
            try:
                module.load_state_dict(state[name])
            except (RuntimeError, KeyError) as err:
                raise RunError(
                    f"stage-1 checkpoint {str(self.init_from)!r}: its {name} does not fit this stage's networks "
                    f"(network config or observation terms differ): {err}"
                ) from err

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
        self.teacher_schedule = TeacherSchedule(
            t.teacher_coef,
            t.teacher_loss_coef,
            teacher_coef_range=t.teacher_coef_range,
            teacher_coef_decay=t.teacher_coef_decay,
            teacher_coef_decay_interval=t.teacher_coef_decay_interval,
            teacher_loss_coef_range=t.teacher_loss_coef_range,
            teacher_loss_coef_decay=t.teacher_loss_coef_decay,
            teacher_loss_coef_decay_interval=t.teacher_loss_coef_decay_interval,
            teacher_loss_coef_direction=t.teacher_loss_coef_direction,
            teacher_supervising_intervals=t.teacher_supervising_intervals,
            teacher_updating_intervals=t.teacher_updating_intervals,
            teacher_apply_interval=t.teacher_apply_interval,
            teacher_update_interval=t.teacher_update_interval,
        )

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

    def _build_curriculum(self):
        c = self.scfg.curriculum
        if not c.enabled:
            return None
        from torchrl_mmppo.training.curriculum import FailureCurriculum

        return FailureCurriculum(self.base_env.num_start_frames.tolist(), bin_frames=c.bin_frames,
                                 lead_frames=c.lead_frames, uniform_mix=c.uniform_mix, decay=c.decay)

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

    def _synced_modules(self) -> list[torch.nn.Module]:
        mods = [self.actor, self.critic]
        if self.dagger is not None:
            mods.append(self.dagger)
        if self.amp_loss is not None:
            mods.append(self.discriminator)
        if self.rnd is not None:
            mods.append(self.rnd)
        return mods

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        state = {
            "iteration": self.iteration,
            "stage": self.stage,
            "frames": self.frames,
            "wall_time": self.wall_time,
            "config": config_to_dict(self.cfg),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "normalizer": self.vecnorm.state_dict(),
            "optim": self.optim.state_dict(),
            "loss": self.loss.state_dict(),
            "lr_schedule": self.lr_schedule.state_dict(),
        }
        if self.dagger is not None:
            state.update(dagger=self.dagger.state_dict(), dagger_optim=self.dagger_optim.state_dict(),
                         dagger_loss=self.dagger_loss.state_dict(), teacher_schedule=self.teacher_schedule.state_dict())
        if self.amp_loss is not None:
            state.update(discriminator=self.discriminator.state_dict(), amp_optim=self.amp_optim.state_dict(),
                         amp_loss=self.amp_loss.state_dict(), style=self.style.state_dict(),
                         amp_generator=self.amp_generator.get_state())
        if self.rnd is not None:
            state.update(rnd=self.rnd.state_dict(), rnd_optim=self.rnd.optimizer.state_dict())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self.wall_time = float(state["wall_time"])
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.vecnorm.load_state_dict(state["normalizer"])
        self.optim.load_state_dict(state["optim"])
        self.loss.load_state_dict(state["loss"])
        self.lr_schedule.load_state_dict(state["lr_schedule"])
        if self.dagger is not None:
            self.dagger.load_state_dict(state["dagger"])
            self.dagger_optim.load_state_dict(state["dagger_optim"])
            self.dagger_loss.load_state_dict(state["dagger_loss"])
            self.teacher_schedule.load_state_dict(state["teacher_schedule"])
        if self.amp_loss is not None:
            self.discriminator.load_state_dict(state["discriminator"])
            self.amp_optim.load_state_dict(state["amp_optim"])
            self.amp_loss.load_state_dict(state["amp_loss"])
            self.style.load_state_dict(state["style"])
            self.amp_generator.set_state(state["amp_generator"])
        if self.rnd is not None:
            self.rnd.load_state_dict(state["rnd"])
            self.rnd.optimizer.load_state_dict(state["rnd_optim"])

    def _resume(self) -> None:
        latest = self.checkpoints.latest()
        if latest is None:
            raise RunError(f"--resume: no checkpoint in {str(self.checkpoints.directory)!r}")
        state = CheckpointManager.load(latest)
        if state.get("stage") != self.stage:
            raise CheckpointError(f"checkpoint {str(latest)!r} is of stage {state.get('stage')}, expected {self.stage}")
        self.load_state_dict(state)
        self._reapply_settings(state.get("config", {}).get(f"stage{self.stage}", {}).get("ppo", {}))
        ranks = state.get("rng", [])
        if len(ranks) != self.ctx.world_size:
            raise RunError(
                f"--resume: the checkpoint was written by {len(ranks)} process(es), this run has {self.ctx.world_size}"
            )
        set_rng_state(ranks[self.ctx.rank])
        collection = state.get("collection")
        if collection is None:
            raise RunError(
                f"--resume: checkpoint {str(latest)!r} has no collection state (it was written by a version that "
                "restarted episodes at every checkpoint); continue it with that version or start the stage anew"
            )
        self._load_collection_state(collection[self.ctx.rank])

    def _reapply_settings(self, saved_ppo: dict) -> None:
        """Settings changed on ``--resume`` (recorded by run.py) win over the values the checkpoint restored."""
        p = self.scfg.ppo
        if torch.is_tensor(getattr(self.loss, "entropy_coeff", None)):
            self.loss.entropy_coeff.fill_(p.entropy_coeff)
        if "lr" in saved_ppo and saved_ppo["lr"] != p.lr:
            if p.schedule not in ("fixed", "adaptive"):
                raise RunError(f"stage{self.stage}.ppo.lr cannot change on resume with the {p.schedule!r} schedule "
                               "(its decay is fixed at the start of the stage); start a new run")
            self.lr_schedule.load_state_dict({**self.lr_schedule.state_dict(), "lr": p.lr})

    def _save(self) -> Path | None:
        rngs = self._gather(rng_state())
        collection = self._gather(self._collection_state())
        if not self.ctx.is_rank0:
            return None
        state = self.state_dict()
        state["rng"] = rngs
        state["collection"] = collection
        return self.checkpoints.save(state, self.iteration)

    def _gather(self, mine: Any) -> list:
        """``mine`` of every rank, in rank order (a one-element list in a single process)."""
        if not self.ctx.active:
            return [mine]
        import torch.distributed as dist

        out = [None] * self.ctx.world_size
        dist.all_gather_object(out, mine)
        return out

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
        self.collector._carrier = carrier.to(self.collector._carrier.device) if self.collector._carrier.device else carrier
        if self.curriculum is not None:
            self.curriculum.load_state_dict(state["curriculum"])
            self.base_env.start_weights = self.curriculum.weights()

    # ------------------------------------------------------------------ one iteration
    def termination_threshold(self, k: int) -> float:
        """The termination threshold on iteration ``k``: linear from ``curriculum.termination_start``
        to ``env.termination_error_threshold`` over ``curriculum.termination_iterations`` iterations."""
        c, final = self.scfg.curriculum, self.scfg.env.termination_error_threshold
        if c.termination_start is None or c.termination_iterations == 0:
            return final
        alpha = min(1.0, k / c.termination_iterations)
        return (1.0 - alpha) * c.termination_start + alpha * final

    def _collect(self) -> TensorDictBase:
        if self.dagger is not None:
            self.dagger.eval()
        batch = next(self._batches)
        if self.dagger is not None:
            self.dagger.train()
        sync_vecnorm(self.vecnorm, self.ctx)
        if self.mirror is not None:
            symmetrize_vecnorm(self.vecnorm, self.mirror)
        return batch

    def _episode_metrics(self, batch: TensorDictBase) -> dict[str, float]:
        nxt = batch.get("next")
        m = {"train/reward": float(nxt.get("reward").mean())}  # the env's reward, before RND / AMP terms
        for key in ("tracking_error", "joint_error", "mpjpe", "mpjpe_local"):
            if key in nxt.keys():
                m[f"train/{key}"] = float(nxt.get(key).float().mean())
        done = nxt.get("done").squeeze(-1)
        if bool(done.any()):
            terminated = nxt.get("terminated").squeeze(-1)[done]
            m["train/success_rate"] = float((~terminated).float().mean())
            m["train/episode_return"] = float(nxt.get("episode_reward").squeeze(-1)[done].mean())
            m["train/episodes"] = float(done.sum())
        return m

    def _step(self, optim, params, loss: torch.Tensor, max_norm: float) -> torch.Tensor:
        return self._joint_step(loss, [(optim, params, max_norm)])[0]

    def _joint_step(self, loss: torch.Tensor, groups: list[tuple]) -> list[torch.Tensor]:
        """One backward of ``loss``, then per ``(optimizer, params, max_norm)`` group its own
        all-reduce, grad clipping and step. The groups' parameters must be disjoint and each term
        of ``loss`` must depend on one group only, so every optimizer sees exactly the gradient
        of its own loss (one autograd pass instead of one per loss)."""
        for optim, _, _ in groups:
            optim.zero_grad(set_to_none=True)
        loss.backward()
        norms = []
        for optim, params, max_norm in groups:
            self.ctx.all_reduce_grads(params)
            norms.append(torch.nn.utils.clip_grad_norm_(params, max_norm))
            optim.step()
        return norms

    def _update(self, batch: TensorDictBase, k: int) -> dict[str, float]:
        p = self.scfg.ppo
        logs: dict[str, list] = {}

        def add(name, value):
            # keep tensors as they are: one device sync per metric per update, not per mini-batch
            logs.setdefault(name, []).append(value.detach() if torch.is_tensor(value) else float(value))

        flat = batch.reshape(-1)
        rb = self.replay_buffer
        rb.empty()
        with quiet_storage_init():  # torchrl's INFO line on the first extend would cut into the progress bar
            rb.extend(flat.exclude("next"))  # the losses read only the current step (GAE already ran)
        lr_steps: list[float] = []
        for _ in range(p.num_epochs):
            for _ in range(p.num_minibatches):
                mb = rb.sample()
                if self.augment is not None:
                    mb = self.augment(mb.exclude("index"))
                # the teacher schedule gated this call: lambda_I is 0 off-schedule, and loss_dagger
                # is present only on DAgger-update iterations
                out = self.objective(mb)
                terms = [key for key in _LOSS_TERMS if key in out.keys()]
                terms += [key for key in out.keys() if key.startswith("loss_") and key not in _LOSS_TERMS]
                total = sum(out[key] for key in terms)
                for key in terms:
                    if _LOSS_TERMS.get(key, key) is not None:
                        add(_LOSS_TERMS.get(key, key), out[key].detach())
                for key, name in (("imitation", "loss/imitation"), ("dagger_student_distance", "train/dagger_student_distance")):
                    if key in out.keys():
                        add(name, out[key])
                # KL(behaviour || current) from the loss's own forward pass: no extra actor pass
                if self.lr_schedule.needs_kl:
                    kl = self.ctx.mean(float(out["kl_gaussian"]))
                    self.lr_schedule.step_minibatch(kl)
                    add("train/kl", kl)
                else:
                    add("train/kl", out["kl_gaussian"])  # a tensor: synced once per update
                lr_steps.append(self.optim.param_groups[0]["lr"])  # the lr this mini-batch's step uses
                groups = [(self.optim, self.params, p.max_grad_norm)]
                if "loss_dagger" in out.keys():  # the DAgger loss touches only LoRA parameters
                    groups.append((self.dagger_optim, self.lora_params, self.scfg.teacher.max_grad_norm))
                add("grad_norm/actor_critic", self._joint_step(total, groups)[0])
        if self.amp_loss is not None:
            a = self.scfg.amp
            if k % a.update_interval == 0 or k < a.pretrain_steps:
                n = max(1, self.amp_replay.current.numel() // a.num_minibatches)
                for _ in range(a.num_minibatches):
                    out = self.amp_loss(self.amp_replay.sample(n))
                    loss = out["loss_discriminator"] + out["loss_gradient_penalty"]
                    self._step(self.amp_optim, list(self.discriminator.parameters()), loss, 1e9)
                    add("loss/discriminator", out["loss_discriminator"].detach())
                    add("loss/gradient_penalty", out["loss_gradient_penalty"].detach())
                    add("amp/expert_accuracy", out["expert_accuracy"])
                    add("amp/policy_accuracy", out["policy_accuracy"])
        if self.rnd is not None:
            rnd_params = list(self.rnd.predictor_network.parameters())
            loss = self.rnd.loss(batch)
            self._step(self.rnd.optimizer, rnd_params, loss, 1e9)
            add("loss/rnd", loss.detach())
        metrics = {name: _mean(v) for name, v in logs.items()}
        # the lr the update's steps used (an adaptive lr moves within an update: its end value alone misleads)
        metrics.update({"schedule/lr": _mean(lr_steps), "schedule/lr_min": min(lr_steps),
                        "schedule/lr_max": max(lr_steps)})
        if "train/kl" in logs:
            metrics["train/kl_last"] = float(logs["train/kl"][-1])  # the policy's whole move over the update
        return metrics

    def _learn(self, batch: TensorDictBase, k: int) -> dict[str, float]:
        """The learner phase of an iteration: batch metrics, reward transforms, GAE, the update."""
        metrics = self._episode_metrics(batch)
        with torch.no_grad():
            if self.rnd is not None:
                batch = self.rnd(batch)
            if self.amp_replay is not None:
                self.amp_replay.extend(batch)
                batch = self.style(batch)
            for key in ("style_reward", "intrinsic_reward"):
                if ("next", key) in batch.keys(True):
                    metrics[f"train/{key}"] = float(batch.get(("next", key)).mean())
            if self.scfg.ppo.reward_scale != 1.0:
                batch.set(("next", "reward"), batch.get(("next", "reward")) * self.scfg.ppo.reward_scale)
            self.gae(batch)
            if self.scfg.ppo.normalize_advantage:
                adv = batch.get("advantage")
                batch.set("advantage", (adv - adv.mean()) / adv.std().clamp_min(1e-8))
        start = time.perf_counter()
        metrics.update(self._update(batch, k))
        metrics["perf/update_s"] = time.perf_counter() - start
        return metrics

    def _iteration(self, k: int) -> dict[str, float]:
        t0 = time.perf_counter()
        flags = None
        if self.teacher_schedule is not None:
            flags = self.teacher_schedule.apply(k, self.objective)
        threshold = self.termination_threshold(k)
        self.base_env.termination_error_threshold = threshold
        batch = self._collect()
        env_flags = self.base_env.read_flags()  # the device's flags, read once per iteration (overflows, bad actions)
        if self.curriculum is not None:
            self.curriculum.update(batch)
            self.base_env.start_weights = self.curriculum.weights()
        t_collect = time.perf_counter() - t0
        with torch_threads(self.update_threads):
            metrics = self._learn(batch, k)
        self.lr_schedule.step_iteration()
        self.collector.update_policy_weights_()
        self.frames += batch.numel() * self.ctx.world_size
        dt = time.perf_counter() - t0
        metrics.update({
            "perf/fps": batch.numel() * self.ctx.world_size / dt,
            "perf/collect_s": t_collect,
            "perf/iteration_s": dt,
            "frames": float(self.frames),
            "curriculum/termination_threshold": threshold,
            **env_flags,
        })
        if self.curriculum is not None:
            w = self.curriculum.weights()
            metrics["curriculum/start_weight_max_over_uniform"] = float(w.max() * w.numel())
        if flags is not None:
            metrics["schedule/rho"] = float(self.dagger_loss.teacher_coef)
            metrics["schedule/lambda_I"] = float(flags.teacher_loss_coef)
            metrics["schedule/imitation_applied"] = float(flags.imitation_applies)
            metrics["schedule/dagger_updated"] = float(flags.dagger_update)
        return metrics

    # ------------------------------------------------------------------ loop
    def train(self, stop_after: int | None = None) -> dict[str, float]:
        """Run the remaining iterations (at most ``stop_after`` in this call); return the last metrics."""
        run, total = self.cfg.run, self.scfg.iterations
        logger = None
        if self.ctx.is_rank0:
            logger = MetricsLogger(self.directory, resume_iteration=self.iteration - 1 if self.iteration else None)
        bar = None
        if self.ctx.is_rank0 and run.progress:
            from tqdm import tqdm

            # tqdm's own estimate is dominated by the first, slow iterations: ours (eta=) uses recent ones
            bar = tqdm(total=total, initial=self.iteration, desc=f"stage {self.stage}", unit="it", dynamic_ncols=True,
                       bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
        recent: list[float] = []
        last: dict[str, float] = {}
        done_here = 0
        try:
            while self.iteration < total and (stop_after is None or done_here < stop_after):
                k = self.iteration
                t0 = time.perf_counter()
                last = self._iteration(k)
                diverged = self._divergence(last)
                if diverged is not None and logger is not None:
                    logger.log(last, step=k)  # the diverged iteration's numbers stay visible in metrics.csv
                if diverged is not None:
                    raise DivergenceError(self._divergence_message(k, diverged))
                self.iteration = k + 1
                done_here += 1
                self.wall_time += time.perf_counter() - t0
                if self.iteration == total:
                    last["dist/max_param_divergence"] = self.check_ranks_in_sync()
                if logger is not None:
                    logger.log(last, step=k)
                if bar is not None:
                    recent = (recent + [last["perf/iteration_s"]])[-10:]
                    bar.update(1)
                    # median of the last 10 iterations: a slow first one or a restart does not swing it
                    bar.set_postfix(eta=_clock(float(np.median(recent)) * (total - self.iteration)),
                                    fps=f"{last['perf/fps']:.0f}", reward=f"{last['train/reward']:.3f}",
                                    ret=f"{last.get('train/episode_return', float('nan')):.2f}",
                                    err=f"{last.get('train/tracking_error', float('nan')):.3f}")
                if self.iteration % run.checkpoint_interval == 0 or self.iteration == total:
                    self._save()
        finally:
            if bar is not None:
                bar.close()
            if logger is not None:
                logger.close()
        return last

    def _divergence(self, metrics: dict[str, float]) -> list[str] | None:
        """What is non-finite after an update: losses, gradient norms, parameters (None: all finite)."""
        bad = [f"{name}={value}" for name, value in metrics.items()
               if name.startswith(("loss/", "grad_norm/")) and not math.isfinite(value)]
        named = {"actor": self.actor, "critic": self.critic, "dagger": self.dagger,
                 "discriminator": getattr(self, "discriminator", None) if self.amp_loss is not None else None,
                 "rnd": self.rnd}
        for name, module in named.items():
            params = [q for q in module.parameters()] if module is not None else []
            if params and not bool(torch.stack([torch.isfinite(q).all() for q in params]).all()):
                bad.append(f"{name} parameters")
        return bad or None

    def _divergence_message(self, k: int, bad: list[str]) -> str:
        latest = self.checkpoints.latest() if self.ctx.is_rank0 else None
        p = self.scfg.ppo
        lower = f"stage{self.stage}.ppo.lr={min(p.lr / 10, 1e-3):g}"
        if latest is not None:
            then = (f"the last good checkpoint {str(latest)!r} is kept (nothing diverged was saved): resume from it "
                    f"with a lower learning rate, e.g. --resume RUN --set {lower}")
        else:
            then = f"no checkpoint was written: start again with a lower learning rate, e.g. --set {lower}"
        lr = self.optim.param_groups[0]["lr"]
        return (f"stage {self.stage} diverged at iteration {k}: non-finite {', '.join(bad)} (learning rate {lr:g}, "
                f"ppo.max_grad_norm {p.max_grad_norm:g}); {then}")

    def check_ranks_in_sync(self) -> float:
        """Max |theta_rank - theta_rank0| over every trained parameter; raises if the ranks diverged."""
        if not self.ctx.active:
            return 0.0
        import torch.distributed as dist

        flat = torch.cat([q.detach().reshape(-1).float() for m in self._synced_modules() for q in m.parameters()])
        ref = flat.clone()
        dist.broadcast(ref, src=0)
        diff = (flat - ref).abs().max()
        dist.all_reduce(diff, op=dist.ReduceOp.MAX)
        if float(diff) != 0.0:
            raise RuntimeError(f"ranks diverged: max parameter difference to rank 0 is {float(diff):.3g}")
        return float(diff)

    def close(self) -> None:
        self.collector.shutdown()
