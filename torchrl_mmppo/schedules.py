"""Per-iteration schedules of DAgger-MMPPO (spec section 5): teacher coefficients and learning rates.

* :class:`TeacherSchedule` answers, for learning iteration ``k`` (0-based), whether the imitation
  term applies, whether the DAgger network is updated, ``rho`` (``teacher_coef``) and ``lambda_I``
  (``teacher_loss_coef``), and writes them into the loss buffers. Every value is a pure function of
  ``k``, so resuming a run only needs ``k``.
* Learning-rate schedules sharing one small protocol (:class:`LRSchedule`): :class:`FixedLR`,
  :class:`AdaptiveKLLR` (rsl_rl's KL rule, per mini-batch), :class:`LinearDecayLR` and
  :class:`CosineDecayLR` (over the TOTAL number of learning iterations, stepped once per iteration),
  built by name with :func:`make_lr_schedule`. The trainer calls ``step_minibatch(kl)`` after every
  mini-batch and ``step_iteration()`` once at the end of every learning iteration; each schedule
  acts on the call that concerns it and ignores the other.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real

import torch
from torch.optim.lr_scheduler import LambdaLR

__all__ = [
    "TEACHER_LOSS_COEF_DIRECTIONS",
    "TeacherSchedule",
    "TeacherFlags",
    "LRSchedule",
    "FixedLR",
    "AdaptiveKLLR",
    "LinearDecayLR",
    "CosineDecayLR",
    "make_lr_schedule",
    "LR_SCHEDULES",
]


#: How lambda_I moves every ``teacher_loss_coef_decay_interval`` iterations.
TEACHER_LOSS_COEF_DIRECTIONS = ("decay", "increase")


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_range(name: str, value, default: float, low: float, high: float) -> tuple[float, float]:
    if value is None:
        return default, default
    if len(value) != 2 or not low <= float(value[0]) <= float(value[1]) <= high:
        raise ValueError(f"{name} must be a (min, max) pair with {low} <= min <= max <= {high}, got {value!r}")
    return float(value[0]), float(value[1])


def _check_decay(name: str, value) -> float | None:
    if value is not None and not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be in [0, 1] (or None for a constant value), got {value!r}")
    return None if value is None else float(value)


def _check_iteration(k) -> int:
    return _check_int("iteration", k, 0)


@dataclass(frozen=True)
class TeacherFlags:
    """What :meth:`TeacherSchedule.apply` decided for one iteration (and wrote into the losses).

    Attributes:
        imitation_applies: the imitation term counts on this iteration (``loss_imitation`` carries
            ``teacher_loss_coef``; otherwise its coefficient is 0).
        dagger_update: the DAgger network is updated on this iteration.
        teacher_coef: rho, written into ``DAggerLoRALoss.teacher_coef`` (``None`` when disabled).
        teacher_loss_coef: lambda_I before the apply gate (``None`` when disabled).
        imitation_coef: the coefficient written into ``MMPPOLoss.teacher_loss_coef``: lambda_I, or 0.

    Example:
        >>> flags = TeacherSchedule(0.8, 0.5, teacher_apply_interval=2).apply(0)
        >>> flags.imitation_applies, flags.dagger_update, flags.imitation_coef
        (False, True, 0.0)
    """

    imitation_applies: bool
    dagger_update: bool
    teacher_coef: float | None
    teacher_loss_coef: float | None
    imitation_coef: float


class TeacherSchedule:
    """The DAgger teacher schedule of spec section 5, as pure functions of the iteration ``k``.

    * Imitation applies on iteration ``k`` iff ``k >= teacher_supervising_intervals`` and
      ``(k + 1) % teacher_apply_interval == 0`` (on every mini-batch of that iteration).
    * The DAgger network is updated iff ``k >= teacher_updating_intervals`` and
      ``(k + 1) % teacher_update_interval == 0``.
    * "Every m iterations" means: the value changes at the END of iterations ``m-1, 2m-1, ...`` (as
      the reference does it), so iteration ``k`` uses the value after ``n = k // m`` changes:

      - ``rho(k) = max(rho_min, rho_0 - n (1 - d) (rho_max - rho_min))`` (linear anneal);
      - ``lambda_I(k) = max(lambda_min, lambda_0 d^n)`` (``teacher_loss_coef_direction="decay"``,
        default) or ``min(lambda_max, lambda_0 + n (1 - d) (lambda_max - lambda_min))``
        (``"increase"``).

      A decay of ``None`` keeps the value constant; a range of ``None`` is ``(value, value)``.
    * ``teacher_coef=None`` disables DAgger (stage 1, plain PPO): imitation never applies, the DAgger
      network is never updated. ``teacher_coef`` and ``teacher_loss_coef`` are set together.

    :meth:`apply` writes ``lambda_I(k)`` (or 0 when imitation does not apply) into
    ``MMPPOLoss.teacher_loss_coef`` and ``rho(k)`` into ``DAggerLoRALoss.teacher_coef``, in place.

    Example:
        >>> sched = TeacherSchedule(0.8, 0.5, teacher_coef_range=(0.2, 0.8), teacher_coef_decay=0.5,
        ...     teacher_coef_decay_interval=10, teacher_loss_coef_decay=0.5, teacher_loss_coef_range=(0.1, 1.0),
        ...     teacher_loss_coef_decay_interval=10, teacher_apply_interval=5)
        >>> [sched.imitation_applies(k) for k in range(5)]
        [False, False, False, False, True]
        >>> sched.rho(9), sched.rho(10), sched.rho(25), sched.lambda_I(10), sched.lambda_I(100)
        (0.8, 0.5, 0.2, 0.25, 0.1)
    """

    def __init__(
        self,
        teacher_coef: float | None = None,
        teacher_loss_coef: float | None = None,
        *,
        teacher_coef_range: tuple[float, float] | None = None,
        teacher_coef_decay: float | None = None,
        teacher_coef_decay_interval: int = 100,
        teacher_loss_coef_range: tuple[float, float] | None = None,
        teacher_loss_coef_decay: float | None = None,
        teacher_loss_coef_decay_interval: int = 100,
        teacher_loss_coef_direction: str = "decay",
        teacher_supervising_intervals: int = 0,
        teacher_updating_intervals: int = 0,
        teacher_apply_interval: int = 5,
        teacher_update_interval: int = 1,
    ):
        if (teacher_coef is None) != (teacher_loss_coef is None):
            raise ValueError(
                "teacher_coef and teacher_loss_coef must be set together (both None disables DAgger); "
                f"got teacher_coef={teacher_coef!r}, teacher_loss_coef={teacher_loss_coef!r}"
            )
        self.enabled = teacher_coef is not None
        if self.enabled and not 0.0 <= float(teacher_coef) <= 1.0:
            raise ValueError(f"teacher_coef (rho) must be in [0, 1], got {teacher_coef!r}")
        if self.enabled and not float(teacher_loss_coef) >= 0.0:
            raise ValueError(f"teacher_loss_coef (lambda_I) must be >= 0, got {teacher_loss_coef!r}")
        if teacher_loss_coef_direction not in TEACHER_LOSS_COEF_DIRECTIONS:
            raise ValueError(
                f"teacher_loss_coef_direction must be 'decay' or 'increase', got {teacher_loss_coef_direction!r}"
            )
        self.teacher_coef = None if teacher_coef is None else float(teacher_coef)
        self.teacher_loss_coef = None if teacher_loss_coef is None else float(teacher_loss_coef)
        self.teacher_coef_range = _check_range("teacher_coef_range", teacher_coef_range, self.teacher_coef, 0.0, 1.0)
        self.teacher_loss_coef_range = _check_range(
            "teacher_loss_coef_range", teacher_loss_coef_range, self.teacher_loss_coef, 0.0, math.inf
        )
        self.teacher_coef_decay = _check_decay("teacher_coef_decay", teacher_coef_decay)
        self.teacher_loss_coef_decay = _check_decay("teacher_loss_coef_decay", teacher_loss_coef_decay)
        for name in ("teacher_coef", "teacher_loss_coef"):
            value, (low, high) = getattr(self, name), getattr(self, name + "_range")
            if self.enabled and getattr(self, name + "_decay") is not None and not low <= value <= high:
                raise ValueError(f"{name}={value} must lie in {name}_range={(low, high)} when it is annealed")
        self.teacher_coef_decay_interval = _check_int("teacher_coef_decay_interval", teacher_coef_decay_interval, 1)
        self.teacher_loss_coef_decay_interval = _check_int(
            "teacher_loss_coef_decay_interval", teacher_loss_coef_decay_interval, 1
        )
        self.teacher_loss_coef_direction = teacher_loss_coef_direction
        self.teacher_supervising_intervals = _check_int(
            "teacher_supervising_intervals", teacher_supervising_intervals, 0
        )
        self.teacher_updating_intervals = _check_int("teacher_updating_intervals", teacher_updating_intervals, 0)
        self.teacher_apply_interval = _check_int("teacher_apply_interval", teacher_apply_interval, 1)
        self.teacher_update_interval = _check_int("teacher_update_interval", teacher_update_interval, 1)
        self.last_iteration: int | None = None

    _CONFIG = (
        "teacher_coef",
        "teacher_loss_coef",
        "teacher_coef_range",
        "teacher_coef_decay",
        "teacher_coef_decay_interval",
        "teacher_loss_coef_range",
        "teacher_loss_coef_decay",
        "teacher_loss_coef_decay_interval",
        "teacher_loss_coef_direction",
        "teacher_supervising_intervals",
        "teacher_updating_intervals",
        "teacher_apply_interval",
        "teacher_update_interval",
    )

    @classmethod
    def from_config(cls, config) -> TeacherSchedule:
        """Build from any object carrying the constructor's settings as attributes of the same names
        (e.g. :class:`~torchrl_mmppo.training.config.TeacherConfig`).

        Example:
            >>> from types import SimpleNamespace
            >>> cfg = SimpleNamespace(**TeacherSchedule(0.8, 0.5).config())
            >>> TeacherSchedule.from_config(cfg).config() == TeacherSchedule(0.8, 0.5).config()
            True
        """
        return cls(**{name: getattr(config, name) for name in cls._CONFIG})

    def imitation_applies(self, k: int) -> bool:
        k = _check_iteration(k)
        return self.enabled and k >= self.teacher_supervising_intervals and (k + 1) % self.teacher_apply_interval == 0

    def dagger_update(self, k: int) -> bool:
        k = _check_iteration(k)
        return self.enabled and k >= self.teacher_updating_intervals and (k + 1) % self.teacher_update_interval == 0

    def rho(self, k: int) -> float | None:
        """``teacher_coef`` on iteration ``k`` (``None`` when DAgger is disabled)."""
        k = _check_iteration(k)
        if not self.enabled:
            return None
        if self.teacher_coef_decay is None:
            return self.teacher_coef
        low, high = self.teacher_coef_range
        n = k // self.teacher_coef_decay_interval
        return max(low, self.teacher_coef - n * (1.0 - self.teacher_coef_decay) * (high - low))

    def lambda_I(self, k: int) -> float | None:  # noqa: N802 (the spec's name)
        """``teacher_loss_coef`` on iteration ``k`` before the apply gate (``None`` when disabled)."""
        k = _check_iteration(k)
        if not self.enabled:
            return None
        if self.teacher_loss_coef_decay is None:
            return self.teacher_loss_coef
        low, high = self.teacher_loss_coef_range
        n = k // self.teacher_loss_coef_decay_interval
        d = self.teacher_loss_coef_decay
        if self.teacher_loss_coef_direction == "decay":
            return max(low, self.teacher_loss_coef * d**n)
        return min(high, self.teacher_loss_coef + n * (1.0 - d) * (high - low))

    def imitation_coef(self, k: int) -> float:
        """The coefficient the imitation term gets on iteration ``k``: ``lambda_I(k)`` or 0."""
        return self.lambda_I(k) if self.imitation_applies(k) else 0.0

    def apply(self, k: int, mmppo_loss=None, dagger_loss=None) -> TeacherFlags:
        """Write iteration ``k``'s coefficients into the losses; return them as :class:`TeacherFlags`.

        ``mmppo_loss.teacher_loss_coef`` gets :meth:`imitation_coef` ``(k)`` (0 when DAgger is
        disabled or imitation does not apply: the coefficient is the imitation term's only gate);
        ``dagger_loss.teacher_coef`` gets ``rho(k)``. Given a
        :class:`~torchrl_mmppo.objectives.DAggerMMPPOLoss` as ``mmppo_loss``, its two parts are
        written and its ``dagger_update`` gate is set to :meth:`dagger_update` ``(k)``.
        """
        flags = TeacherFlags(
            imitation_applies=self.imitation_applies(k),
            dagger_update=self.dagger_update(k),
            teacher_coef=self.rho(k),
            teacher_loss_coef=self.lambda_I(k),
            imitation_coef=self.imitation_coef(k) if self.enabled else 0.0,
        )
        from torchrl_mmppo.objectives.composite import DAggerMMPPOLoss

        if isinstance(mmppo_loss, DAggerMMPPOLoss):
            if dagger_loss is not None:
                raise ValueError("pass either a DAggerMMPPOLoss or the two losses, not both")
            mmppo_loss.dagger_update = flags.dagger_update
            mmppo_loss, dagger_loss = mmppo_loss.ppo_loss, mmppo_loss.dagger_loss
        if mmppo_loss is not None:
            buffer = getattr(mmppo_loss, "teacher_loss_coef", None)
            if buffer is None:
                if self.enabled:
                    raise ValueError(
                        "this TeacherSchedule has teacher_loss_coef set but the MMPPOLoss was built with "
                        "teacher_loss_coef=None (no imitation term); build it with a float teacher_loss_coef"
                    )
            else:
                buffer.fill_(flags.imitation_coef)
        if dagger_loss is not None:
            if not self.enabled:
                raise ValueError("a DAgger loss was given but this TeacherSchedule has teacher_coef=None (disabled)")
            buffer = getattr(dagger_loss, "teacher_coef", None)
            if not isinstance(buffer, torch.Tensor):
                raise AttributeError(f"{type(dagger_loss).__name__} has no tensor buffer 'teacher_coef' to write rho into")
            buffer.fill_(flags.teacher_coef)
        self.last_iteration = _check_iteration(k)
        return flags

    def config(self) -> dict:
        return {name: getattr(self, name) for name in self._CONFIG}

    def state_dict(self) -> dict:
        return {"last_iteration": self.last_iteration, "config": self.config()}

    def load_state_dict(self, state: dict, strict: bool = True) -> None:
        """Restore ``last_iteration``; with ``strict`` a checkpoint made with other settings raises."""
        if strict:
            saved = {k: tuple(v) if isinstance(v, list) else v for k, v in state["config"].items()}
            diff = {k: (saved.get(k), v) for k, v in self.config().items() if saved.get(k) != v}
            if diff:
                raise ValueError(
                    f"TeacherSchedule settings differ from the checkpoint's ((saved, current) per name): {diff}; "
                    "pass strict=False to keep the current settings"
                )
        self.last_iteration = state["last_iteration"]


class LRSchedule:
    """Common protocol of the learning-rate schedules (writes the lr into every param group).

    ``step_minibatch(kl=None)`` after every mini-batch (only :class:`AdaptiveKLLR` uses it; it
    needs ``kl`` when ``needs_kl``), ``step_iteration()`` at the end of every learning iteration
    (linear / cosine step there; every schedule counts ``iteration``), ``lr`` the current value.
    """

    needs_kl = False

    def __init__(self, optimizer: torch.optim.Optimizer):
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(f"expected a torch.optim.Optimizer, got {type(optimizer).__name__}")
        self.optimizer = optimizer
        self.iteration = 0

    @property
    def lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    def _write(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def step_minibatch(self, kl=None) -> float:
        return self.lr

    def step_iteration(self) -> float:
        self.iteration += 1
        return self.lr

    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "lr": self.lr}

    def load_state_dict(self, state: dict) -> None:
        self.iteration = int(state["iteration"])
        self._write(float(state["lr"]))


class FixedLR(LRSchedule):
    """A constant learning rate (``schedule="fixed"``).

    Example:
        >>> import torch
        >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
        >>> FixedLR(opt, lr=1e-3).lr
        0.001
    """

    def __init__(self, optimizer: torch.optim.Optimizer, lr: float | None = None):
        super().__init__(optimizer)
        if lr is not None:
            if not float(lr) > 0:
                raise ValueError(f"lr must be > 0, got {lr!r}")
            self._write(float(lr))


class AdaptiveKLLR(LRSchedule):
    """rsl_rl's adaptive learning rate (``schedule="adaptive"``): the lr follows a KL target.

    With ``kl`` the mean Gaussian ``KL(old || new)`` of the mini-batch (``kl_gaussian`` of
    :class:`~torchrl_mmppo.objectives.MMPPOLoss` with ``return_behavior_kl=True``):
    ``kl > 2 desired_kl`` -> ``lr = max(min_lr, lr / factor)``; ``0 < kl < desired_kl / 2`` ->
    ``lr = min(max_lr, lr * factor)``; otherwise unchanged.

    ``decide="minibatch"`` (rsl_rl's rule) decides after every mini-batch. The KL is measured
    against the behaviour policy that collected the batch, so it is 0 at the first mini-batch of
    every update and grows with each optimiser step: the lr climbs by ``factor`` per mini-batch at
    the start of each update and falls back at its end (with 5 epochs x 4 mini-batches on the
    CMU humanoid: from ``min_lr`` to ~7.6x ``min_lr`` and back, every iteration), so the lr after
    the update always reads ``min_lr``. ``decide="iteration"`` makes one decision per update, in
    :meth:`step_iteration`, from the KL of the update's last mini-batch (the policy's whole move
    over the update): the lr is then constant within an update. After ``max_lr_restriction_epoch``
    iterations (``iteration > max_lr_restriction_epoch``) the cap becomes
    ``max_lr_after_certain_epoch``, likewise the floor with ``min_lr_*``; ``None`` disables a
    restriction. When a bound moves, the lr is clamped into the new ``[min, max]`` on the next
    mini-batch. The iteration is counted by :meth:`step_iteration` (or passed explicitly).

    Example:
        >>> import torch
        >>> opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
        >>> sched = AdaptiveKLLR(opt, desired_kl=0.01)
        >>> sched.step_minibatch(kl=0.05), sched.step_minibatch(kl=0.001), opt.param_groups[0]["lr"]
        (0.0006666666666666666, 0.001, 0.001)
        >>> per_update = AdaptiveKLLR(opt, lr=1e-3, desired_kl=0.01, decide="iteration")
        >>> per_update.step_minibatch(kl=0.0), per_update.step_minibatch(kl=0.05), per_update.step_iteration()
        (0.001, 0.001, 0.0006666666666666666)
    """

    needs_kl = True
    DECISIONS = ("minibatch", "iteration")

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        lr: float | None = None,
        desired_kl: float = 0.01,
        min_lr: float = 1e-4,
        max_lr: float = 1e-2,
        max_lr_after_certain_epoch: float | None = 5e-3,
        max_lr_restriction_epoch: int | None = 25000,
        min_lr_after_certain_epoch: float | None = 5e-5,
        min_lr_restriction_epoch: int | None = 25000,
        factor: float = 1.5,
        decide: str = "minibatch",
    ):
        super().__init__(optimizer)
        if decide not in self.DECISIONS:
            raise ValueError(f"decide must be one of {list(self.DECISIONS)}, got {decide!r}")
        self.decide = decide
        self._last_kl: float | None = None
        lr = float(optimizer.param_groups[0]["lr"] if lr is None else lr)
        if not float(desired_kl) > 0:
            raise ValueError(f"desired_kl must be > 0, got {desired_kl!r}")
        if not float(factor) > 1:
            raise ValueError(f"factor must be > 1, got {factor!r}")
        if not 0 < min_lr <= lr <= max_lr:
            raise ValueError(f"the learning rate must lie in [min_lr, max_lr] = [{min_lr}, {max_lr}] with min_lr > 0, got lr={lr}")
        self.desired_kl, self.factor = float(desired_kl), float(factor)
        self.min_lr, self.max_lr = float(min_lr), float(max_lr)
        self.max_lr_after_certain_epoch = max_lr_after_certain_epoch
        self.max_lr_restriction_epoch = max_lr_restriction_epoch
        self.min_lr_after_certain_epoch = min_lr_after_certain_epoch
        self.min_lr_restriction_epoch = min_lr_restriction_epoch
        for name in ("max_lr_restriction_epoch", "min_lr_restriction_epoch"):
            if getattr(self, name) is not None:
                _check_int(name, getattr(self, name), 0)
        lows = [self.min_lr] + ([min_lr_after_certain_epoch] if min_lr_restriction_epoch is not None else [])
        highs = [self.max_lr] + ([max_lr_after_certain_epoch] if max_lr_restriction_epoch is not None else [])
        if any(v is None or not v > 0 for v in lows + highs) or max(lows) > min(highs):
            raise ValueError(
                f"every lr floor {lows} must be > 0 and <= every lr cap {highs} "
                "(min_lr / min_lr_after_certain_epoch vs max_lr / max_lr_after_certain_epoch)"
            )
        self._lr = lr
        self._write(lr)

    def bounds(self, iteration: int) -> tuple[float, float]:
        """``(min_lr, max_lr)`` in force on ``iteration``."""
        low, high = self.min_lr, self.max_lr
        if self.min_lr_restriction_epoch is not None and iteration > self.min_lr_restriction_epoch:
            low = float(self.min_lr_after_certain_epoch)
        if self.max_lr_restriction_epoch is not None and iteration > self.max_lr_restriction_epoch:
            high = float(self.max_lr_after_certain_epoch)
        return low, high

    @property
    def lr(self) -> float:
        return self._lr

    def step_minibatch(self, kl=None, iteration: int | None = None) -> float:
        if kl is None:
            raise ValueError("AdaptiveKLLR.step_minibatch needs the mini-batch KL (MMPPOLoss(return_behavior_kl=True) outputs it)")
        kl = float(kl)
        if not math.isfinite(kl):
            raise ValueError(f"the KL must be finite, got {kl}")
        if self.decide == "iteration":
            self._last_kl = kl
            return self._lr
        return self._decide(kl, self.iteration if iteration is None else _check_iteration(iteration))

    def step_iteration(self) -> float:
        """Count a finished update; with ``decide="iteration"`` apply the rule to its last KL first."""
        if self.decide == "iteration" and self._last_kl is not None:
            self._decide(self._last_kl, self.iteration)
            self._last_kl = None
        return super().step_iteration()

    def _decide(self, kl: float, iteration: int) -> float:
        low, high = self.bounds(iteration)
        lr = self._lr
        if kl > 2.0 * self.desired_kl:
            lr = lr / self.factor
        elif 0.0 < kl < 0.5 * self.desired_kl:
            lr = lr * self.factor
        self._lr = min(high, max(low, lr))
        self._write(self._lr)
        return self._lr

    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "lr": self._lr}

    def load_state_dict(self, state: dict) -> None:
        self.iteration = int(state["iteration"])
        self._lr = float(state["lr"])
        self._write(self._lr)


class _DecayLR(LRSchedule):
    """Decay from each group's lr to ``min_lr`` over ``total_iterations`` learning iterations.

    ``lr(k) = min_lr + (lr_0 - min_lr) * shape(min(k, T) / T)`` with ``shape(0) = 1``,
    ``shape(1) = 0``: a pure function of the number ``k`` of completed iterations, reaching
    ``min_lr`` after ``T`` calls to :meth:`step_iteration` and staying there (never below, never
    negative, never back up). Wraps :class:`torch.optim.lr_scheduler.LambdaLR`.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, total_iterations: int, *, min_lr: float = 0.0):
        super().__init__(optimizer)
        self.total_iterations = _check_int("total_iterations", total_iterations, 1)
        if not isinstance(min_lr, Real) or not min_lr >= 0:
            raise ValueError(f"min_lr must be >= 0, got {min_lr!r}")
        self.min_lr = float(min_lr)
        bases = [float(g.get("initial_lr", g["lr"])) for g in optimizer.param_groups]
        if any(not b > 0 or b < self.min_lr for b in bases):
            raise ValueError(f"every param group's lr must be > 0 and >= min_lr={self.min_lr}, got {bases}")
        self._scheduler = LambdaLR(optimizer, [self._factor(b) for b in bases])

    def _shape(self, progress: float) -> float:
        raise NotImplementedError

    def _factor(self, base: float):
        def factor(k: int) -> float:
            return self.lr_at(k, base) / base

        return factor

    def lr_at(self, k: int, base_lr: float | None = None) -> float:
        """The lr after ``k`` completed iterations (of the first param group by default)."""
        base = self._scheduler.base_lrs[0] if base_lr is None else base_lr
        progress = min(_check_iteration(k), self.total_iterations) / self.total_iterations
        return max(self.min_lr, self.min_lr + (base - self.min_lr) * self._shape(progress))

    def step_iteration(self) -> float:
        self.iteration += 1
        self._scheduler.step()
        return self.lr

    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "scheduler": self._scheduler.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.iteration = int(state["iteration"])
        self._scheduler.load_state_dict(state["scheduler"])
        for group, base in zip(self.optimizer.param_groups, self._scheduler.base_lrs):
            group["lr"] = self.lr_at(self.iteration, base)


class LinearDecayLR(_DecayLR):
    """Linear decay to ``min_lr`` over the total number of learning iterations (``"linear"``).

    Example:
        >>> import torch
        >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        >>> sched = LinearDecayLR(opt, total_iterations=4, min_lr=0.2)
        >>> [round(sched.lr_at(k), 6) for k in range(6)]
        [1.0, 0.8, 0.6, 0.4, 0.2, 0.2]
    """

    def _shape(self, progress: float) -> float:
        return 1.0 - progress


class CosineDecayLR(_DecayLR):
    """Cosine decay to ``min_lr`` over the total number of learning iterations (``"cosine"``).

    Example:
        >>> import torch
        >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        >>> sched = CosineDecayLR(opt, total_iterations=2)
        >>> [round(sched.lr_at(k), 6) for k in range(4)]
        [1.0, 0.5, 0.0, 0.0]
    """

    def _shape(self, progress: float) -> float:
        return 0.5 * (1.0 + math.cos(math.pi * progress))


LR_SCHEDULES = {"fixed": FixedLR, "adaptive": AdaptiveKLLR, "linear": LinearDecayLR, "cosine": CosineDecayLR}


def make_lr_schedule(name: str, optimizer: torch.optim.Optimizer, *, total_iterations: int | None = None, **kwargs):
    """Build a learning-rate schedule by name: ``"fixed"``, ``"adaptive"``, ``"linear"``, ``"cosine"``.

    ``kwargs`` go to the class (``lr`` for fixed; ``desired_kl``, ``min_lr``, ``max_lr``, ... for
    adaptive; ``min_lr`` for linear / cosine, which also need ``total_iterations``).

    Example:
        >>> import torch
        >>> opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
        >>> type(make_lr_schedule("cosine", opt, total_iterations=100)).__name__
        'CosineDecayLR'
    """
    if name not in LR_SCHEDULES:
        raise ValueError(f"unknown learning-rate schedule {name!r}; valid names are {list(LR_SCHEDULES)}")
    if name in ("linear", "cosine"):
        if total_iterations is None:
            raise ValueError(f"the {name!r} schedule needs total_iterations (the total number of learning iterations)")
        return LR_SCHEDULES[name](optimizer, total_iterations, **kwargs)
    return LR_SCHEDULES[name](optimizer, **kwargs)
