"""One training stage of DAgger-MMPPO, wired from TorchRL components: the loop and the update here,
the construction of the parts and the registry of their state in :mod:`torchrl_mmppo.training.build`.

Data flows one way (ARCHITECTURE.md): ``HumanoidMimicEnv`` (+ ``VecNormV2`` observation
normalisation) -> TorchRL ``Collector`` (policy: the student actor and the critic, plus in stage 2 the
DAgger network writing ``("dagger", ...)``) -> optional RND intrinsic reward and AMP style reward on
the batch -> ``ReuseValueGAE`` (TorchRL's GAE on the values stored at collection) -> whole-batch
advantage normalisation -> ``TensorDictReplayBuffer(RowGatherStorage, SamplerWithoutReplacement,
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

Root assist (``assist.*`` of a full-physics stage, :class:`~torchrl_mmppo.training.sections.RootAssistConfig`):
before each iteration's collection ``env.root_assist_scale`` is set to ``assist.start * max(0, 1 - k /
assist.decay_iterations)`` (logged as ``schedule/root_assist_scale``), so the stage-1 teacher meets a
floating base that is held toward the reference at first and released over the stage.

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
from tensordict import TensorDictBase

from torchrl_mmppo._quiet import quiet_storage_init
from torchrl_mmppo.training.build import StageParts
from torchrl_mmppo.training.checkpoint import CheckpointError, CheckpointManager, rng_state, set_rng_state
from torchrl_mmppo.training.config import TrainConfig, config_from_dict
from torchrl_mmppo.training.distributed import DistContext
from torchrl_mmppo.training.report import MetricsLogger
from torchrl_mmppo.training.threads import learner_threads, torch_threads
from torchrl_mmppo.transforms.normalize import symmetrize_vecnorm, sync_vecnorm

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


def _add(logs: dict[str, list], name: str, value) -> None:
    """Append one mini-batch's ``value`` of metric ``name``; tensors are kept as they are (one device
    sync per metric per update, not per mini-batch)."""
    logs.setdefault(name, []).append(value.detach() if torch.is_tensor(value) else float(value))


class StageTrainer(StageParts):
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
            theirs = config_from_dict(init_state["config"]).stage1.env.action_mode if "config" in init_state else None
            if theirs is not None and theirs != self.scfg.env.action_mode:
                raise RunError(f"init_from {str(init_from)!r}: stage 1 was trained with env.action_mode={theirs!r}, "
                               f"this stage uses {self.scfg.env.action_mode!r}: the stage-1 actor's actions mean "
                               f"something else here; set env.action_mode={theirs} or train stage 1 in this mode")
            self.init_from = ckpt
        else:
            self.init_from = None
        if self.scfg.teacher.enabled and init_state is None:
            raise RunError(
                f"stage {stage} trains with the DAgger teacher (stage{stage}.teacher.enabled=true), which is built "
                "from a stage-1 actor: pass --init-from RUN (a run folder with stage1/checkpoints) or run both stages"
            )

        self._build_parts(init_state)

        self.iteration = 0
        self.frames = 0
        self.wall_time = 0.0
        self.ctx.broadcast_parameters(list(self._synced.values()))
        if resume:
            self._resume()

    # ------------------------------------------------------------------ construction
    def _load_init(self, state: dict) -> None:
        handed_off = (("actor", self.actor), ("critic", self.critic)) if self.scfg.critic_handoff else (("actor", self.actor),)
        for name, module in handed_off:
            try:
                module.load_state_dict(state[name])
            except (RuntimeError, KeyError) as err:
                raise RunError(
                    f"stage-1 checkpoint {str(self.init_from)!r}: its {name} does not fit this stage's networks "
                    f"(network config or observation terms differ): {err}"
                ) from err

    # ------------------------------------------------------------------ state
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
        if "scale" in batch.keys():  # the exploration noise the batch was collected with (a Gaussian actor)
            m["train/action_std"] = float(batch.get("scale").float().mean())
        return m

    def _joint_step(self, loss: torch.Tensor, groups: list[tuple]) -> list[torch.Tensor]:
        """One backward of ``loss``, then per ``(optimizer, params, max_norm)`` group its own
        all-reduce, grad clipping (none when ``max_norm`` is ``None``: its norm is then ``None``) and
        step. The groups' parameters must be disjoint and each term of ``loss`` must depend on one
        group only, so every optimizer sees exactly the gradient of its own loss (one autograd pass
        instead of one per loss)."""
        for optim, _, _ in groups:
            optim.zero_grad(set_to_none=True)
        loss.backward()
        norms = []
        for optim, params, max_norm in groups:
            self.ctx.all_reduce_grads(params)
            norms.append(None if max_norm is None else torch.nn.utils.clip_grad_norm_(params, max_norm))
            optim.step()
        return norms

    def _update(self, batch: TensorDictBase, k: int) -> dict[str, float]:
        """The update of iteration ``k``: PPO (+ imitation, mirror, DAgger) epochs, the discriminator, RND."""
        p = self.scfg.ppo
        logs: dict[str, list] = {}
        rb = self.replay_buffer
        rb.empty()
        flat = batch.reshape(-1).exclude("next")  # the losses read only the current step (GAE already ran)
        with quiet_storage_init():  # torchrl's INFO line on the first extend would cut into the progress bar
            rb.extend(flat)
        input_base = None  # the DAgger network's frozen input layer over the batch, gathered per mini-batch
        if self.dagger_input_cache is not None and self.objective.dagger_update:
            with torch.no_grad():
                input_base = self.dagger_input_cache.compute(flat)
        lr_steps = [self._minibatch_step(rb.sample(), logs, input_base) for _ in range(p.num_epochs * p.num_minibatches)]
        if self.amp_loss is not None:
            self._discriminator_update(k, logs)
        if self.rnd is not None:
            loss = self.rnd.loss(batch)
            self._joint_step(loss, [(self.rnd.optimizer, list(self.rnd.predictor_network.parameters()), None)])
            _add(logs, "loss/rnd", loss.detach())
        metrics = {name: _mean(v) for name, v in logs.items()}
        # the lr the update's steps used (an adaptive lr moves within an update: its end value alone misleads)
        metrics.update({"schedule/lr": _mean(lr_steps), "schedule/lr_min": min(lr_steps),
                        "schedule/lr_max": max(lr_steps)})
        if "train/kl" in logs:
            metrics["train/kl_last"] = float(logs["train/kl"][-1])  # the policy's whole move over the update
        return metrics

    def _minibatch_step(self, mb: TensorDictBase, logs: dict[str, list], input_base: torch.Tensor | None = None) -> float:
        """One optimiser step of the objective on mini-batch ``mb``; returns the lr the step used."""
        if input_base is not None:
            mb.set(self.dagger_loss.tensor_keys.input_base, input_base.index_select(0, mb.get("index")))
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
                _add(logs, _LOSS_TERMS.get(key, key), out[key].detach())
        for key, name in (("imitation", "loss/imitation"), ("dagger_student_distance", "train/dagger_student_distance")):
            if key in out.keys():
                _add(logs, name, out[key])
        # KL(behaviour || current) from the loss's own forward pass: no extra actor pass
        if self.lr_schedule.needs_kl:
            kl = self.ctx.mean(float(out["kl_gaussian"]))
            self.lr_schedule.step_minibatch(kl)
            _add(logs, "train/kl", kl)
        else:
            _add(logs, "train/kl", out["kl_gaussian"])  # a tensor: synced once per update
        lr = self.optim.param_groups[0]["lr"]  # the lr this mini-batch's step uses
        groups = [(self.optim, self.params, self.scfg.ppo.max_grad_norm)]
        if "loss_dagger" in out.keys():  # the DAgger loss touches only LoRA parameters
            groups.append((self.dagger_optim, self.lora_params, self.scfg.teacher.max_grad_norm))
        _add(logs, "grad_norm/actor_critic", self._joint_step(total, groups)[0])
        return lr

    def _discriminator_update(self, k: int, logs: dict[str, list]) -> None:
        a = self.scfg.amp
        if not (k % a.update_interval == 0 or k < a.pretrain_steps):
            return
        n = max(1, self.amp_replay.current.numel() // a.num_minibatches)
        params = list(self.discriminator.parameters())
        for _ in range(a.num_minibatches):
            out = self.amp_loss(self.amp_replay.sample(n))
            self._joint_step(out["loss_discriminator"] + out["loss_gradient_penalty"], [(self.amp_optim, params, None)])
            _add(logs, "loss/discriminator", out["loss_discriminator"].detach())
            _add(logs, "loss/gradient_penalty", out["loss_gradient_penalty"].detach())
            _add(logs, "amp/expert_accuracy", out["expert_accuracy"])
            _add(logs, "amp/policy_accuracy", out["policy_accuracy"])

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
        assist = self.scfg.assist.scale(k)  # from the iteration: a resumed run applies the same scales
        if self.scfg.assist.enabled:
            self.base_env.root_assist_scale = assist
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
        if self.scfg.assist.enabled:
            metrics["schedule/root_assist_scale"] = assist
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
        for name, module in self._synced.items():  # the trained modules (actor, critic, dagger, discriminator, rnd)
            params = list(module.parameters())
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

        flat = torch.cat([q.detach().reshape(-1).float() for m in self._synced.values() for q in m.parameters()])
        ref = flat.clone()
        dist.broadcast(ref, src=0)
        diff = (flat - ref).abs().max()
        dist.all_reduce(diff, op=dist.ReduceOp.MAX)
        if float(diff) != 0.0:
            raise RuntimeError(f"ranks diverged: max parameter difference to rank 0 is {float(diff):.3g}")
        return float(diff)

    def close(self) -> None:
        self.collector.shutdown()
