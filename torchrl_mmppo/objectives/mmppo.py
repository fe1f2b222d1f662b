"""MMPPOLoss: TorchRL's ClipPPOLoss plus the DAgger imitation term (spec sections 2-3, 8).

Also the seed's :class:`SmoothL2Loss` (Huber) and :class:`L2Loss` (MSE), used by the imitation
``"huber"`` mode and by the DAgger loss.
"""
from __future__ import annotations

import contextlib
import math
import numbers
import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import distributions as D, nn
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import _validate_clip_epsilon
from torchrl.objectives.value import TD0Estimator

from torchrl_mmppo.envs.mirror import MirrorOperator
from torchrl_mmppo.objectives.mirror import mirror_loss
from torchrl_mmppo.objectives.utils import batch_mask, eval_mode, gaussian_kl, gaussian_loc_scale, masked_mean
from torchrl_mmppo.objectives.value import missing_next_entries, time_breaks

__all__ = ["MMPPOLoss", "SmoothL2Loss", "L2Loss", "TEACHER_COEF_MODES"]

#: The imitation modes of spec section 3, in the order the docs list them.
TEACHER_COEF_MODES = ("kl", "original_kl", "norm", "mse", "huber")

# the DAgger-network keys each mode reads (``kl`` uses the stored sampled action only)
_MODE_KEYS = {
    "kl": ("dagger_action",),
    "original_kl": ("dagger_loc", "dagger_scale"),
    "norm": ("dagger_loc",),
    "mse": ("dagger_loc",),
    "huber": ("dagger_loc",),
}


# coefficients that must be finite and >= 0, in the constructor and when assigned later
_NON_NEGATIVE = ("teacher_loss_coef", "mirror_loss_coeff", "entropy_coeff", "critic_coeff")


def _check_clip_epsilon(clip_epsilon) -> None:
    """ClipPPOLoss validates an asymmetric ``(low, high)`` itself; a symmetric float it takes unchecked, for
    backward compatibility. Here it gets the same check and messages (TorchRL's own validator), because
    a negative or >= 1 threshold inverts or empties the ratio's clip range, and NaN or inf is never one."""
    if isinstance(clip_epsilon, (tuple, list)):
        return
    value = float(clip_epsilon)
    if not math.isfinite(value):
        raise ValueError(f"MMPPOLoss clip_epsilon must be a finite number, got {clip_epsilon}")
    _validate_clip_epsilon(value)


def _check_non_negative(name: str, value) -> None:
    if isinstance(value, numbers.Real) and not isinstance(value, bool) and not (math.isfinite(value) and value >= 0):
        raise ValueError(f"MMPPOLoss {name} must be a finite number >= 0, got {value}")


class SmoothL2Loss(nn.HuberLoss):
    """The seed's Huber loss: ``0.5 x^2`` if ``|x| < delta`` else ``delta (|x| - 0.5 delta)``, mean.

    A thin, named subclass of :class:`torch.nn.HuberLoss` (same formula), with ``x = input - target``.

    Args:
        delta: threshold between the quadratic and the linear branch (``> 0``). Default ``1.0``.
        reduction: ``"mean"`` (default, the seed's), ``"sum"`` or ``"none"``.

    Example:
        >>> import torch
        >>> SmoothL2Loss(delta=1.0)(torch.tensor([0.5, 3.0]), torch.zeros(2))
        tensor(1.3125)
    """

    def __init__(self, delta: float = 1.0, reduction: str = "mean"):
        if not delta > 0:
            raise ValueError(f"SmoothL2Loss delta must be > 0, got {delta}")
        super().__init__(reduction=reduction, delta=float(delta))


class L2Loss(nn.MSELoss):
    """The seed's L2 loss: ``mean((input - target)^2)`` (a named :class:`torch.nn.MSELoss`).

    Example:
        >>> import torch
        >>> L2Loss()(torch.tensor([1.0, 3.0]), torch.zeros(2))
        tensor(5.)
    """

    def __init__(self, reduction: str = "mean"):
        super().__init__(reduction=reduction)


class MMPPOLoss(ClipPPOLoss):
    """Clipped PPO loss plus the DAgger imitation term of DAgger-MMPPO (and an optional mirror term).

    A drop-in :class:`~torchrl.objectives.ClipPPOLoss`: every ClipPPOLoss argument passes through
    with ClipPPOLoss's own default, and with ``teacher_loss_coef=None`` (the default) the loss is
    exactly ClipPPOLoss built with the same arguments: the same outputs, gradients, keys, state and
    errors, whatever else the input holds (``tests/objectives/test_mmppo_drop_in.py``; the three
    exceptions are below). Otherwise the output also holds

    * ``loss_imitation = teacher_loss_coef * L_imit`` (0 when the coefficient is 0), and
    * ``imitation``: ``L_imit`` detached, a diagnostic,

    where ``L_imit`` pulls the student ``N(mu_S, sigma_S)`` toward the DAgger network
    ``N(mu_D, sigma_D)`` according to ``teacher_coef_mode`` (spec section 3):

    * ``"kl"`` (default): ``-log pi_S(a_D | s)``, the student's negative log-likelihood of the
      stored sampled DAgger action, summed over action dims;
    * ``"original_kl"``: ``KL(N(mu_D, sigma_D) || N(mu_S, sigma_S))`` summed over action dims;
    * ``"norm"``: ``||mu_S - mu_D||_2`` per sample; ``"mse"``: ``mean((mu_S - mu_D)^2)``;
    * ``"huber"``: :class:`SmoothL2Loss` ``(mu_S, mu_D)`` with ``huber_delta``.

    ``L_imit`` is a mean over the batch rows it uses, whatever ``reduction`` says (``"mean"`` and
    ``"sum"`` both give the batch mean, so the term never scales with the batch size); with
    ``reduction="none"`` ``loss_imitation`` is the per-sample term, 0 on the rows not used. The rows
    used are those where ``is_mirrored`` is False (all rows when the key is absent) and where
    TorchRL's loss mask (``loss_mask_key``, e.g. ``"shifted_valid"``) holds. The student Gaussian is
    taken (by :func:`~torchrl_mmppo.objectives.utils.gaussian_loc_scale`, pre-squash for TanhNormal)
    from the very distribution ClipPPOLoss builds for the ratio: the actor runs once per call.
    ``mu_D`` / ``sigma_D``: if ``dagger_network`` is given (any TensorDictModule writing
    ``dagger_loc`` / ``dagger_scale``) it runs under ``no_grad`` and in eval mode on the used rows,
    else the stored keys are read; either way they are constants, so the imitation gradient reaches
    the actor's parameters only (loc, and the scale where the mode uses it). The DAgger network is
    NOT registered as a submodule: its (LoRA) parameters are not in ``loss.parameters()``, they have
    their own optimizer.

    ``teacher_loss_coef`` (and ``mirror_loss_coeff``) are registered float buffers, so a schedule
    changes them in place (``loss.teacher_loss_coef.fill_(0.0)`` or ``loss.teacher_loss_coef = 0.0``).

    With ``mirror`` (a :class:`~torchrl_mmppo.envs.mirror.MirrorOperator`) and ``mirror_loss_coeff``
    the output holds ``loss_mirror = mirror_loss_coeff * mirror_loss(actor, rows, mirror)`` (spec
    section 8, always a scalar batch mean), computed on the original (not mirrored) rows only.

    Where ClipPPOLoss would go on to a silently wrong loss or a traceback from inside TorchRL,
    MMPPOLoss says so instead: a symmetric ``clip_epsilon`` is checked as ClipPPOLoss checks an
    asymmetric one, with the same messages (``non-negative``, ``< 1``; ClipPPOLoss leaves a float
    unchecked), and must be finite; a batch without an ``advantage`` that lacks the ``("next", ...)``
    entries the value estimator reads raises ``KeyError`` naming them; and when the estimator runs on a
    batch whose time dimension is not a trajectory (a shuffled mini-batch, see
    :func:`~torchrl_mmppo.objectives.value.time_breaks`) a ``RuntimeWarning`` says so, once.

    Args:
        actor_network: probabilistic actor with a Gaussian distribution (IndependentNormal, Normal,
            TanhNormal) whose scale is a trained parameter.
        critic_network: value operator writing ``state_value``.

    Keyword Args:
        dagger_network: optional module recomputing ``mu_D`` / ``sigma_D``; see above.
        **kwargs: every ClipPPOLoss argument (``clip_epsilon``, ``entropy_coeff``, ``critic_coeff``,
            ``clip_value``, ``loss_critic_type``, ``normalize_advantage``, ``reduction``,
            ``functional``, ``separate_losses``...), with ClipPPOLoss's defaults. The training
            recipe's choices (rsl_rl's: no entropy bonus, clipped squared-error value loss) are
            set in its config (:class:`~torchrl_mmppo.training.config.PPOConfig`).
        teacher_coef_mode: one of ``"kl"``, ``"original_kl"``, ``"norm"``, ``"mse"``, ``"huber"``.
        teacher_loss_coef: ``lambda_I`` (``>= 0``); ``None`` disables the imitation term.
        huber_delta: ``delta`` of the ``"huber"`` mode. Default ``1.0``.
        mirror_loss_coeff, mirror: the mirror term; both or neither.
        return_student_loc: also output ``student_loc``, the current student mean ``mu_S`` of every
            row ``[*B, A]``, detached, from the ratio's forward pass. Put it in the mini-batch
            (``mb.set("student_loc", out["student_loc"])``) before calling
            :class:`~torchrl_mmppo.objectives.DAggerLoRALoss`, which then skips its own student forward.
        return_behavior_kl: also output ``kl_gaussian``, the detached mean ``KL(behaviour || current)``
            of the stored ``loc`` / ``scale`` and the current Gaussian (what
            :class:`~torchrl_mmppo.schedules.AdaptiveKLLR` watches; no extra actor pass). Off by
            default, so the input's ``loc`` / ``scale`` are not read.

    Accepted keys (``set_keys``): ClipPPOLoss's, plus ``dagger_action=("dagger", "action")``,
    ``dagger_loc=("dagger", "loc")``, ``dagger_scale=("dagger", "scale")`` and
    ``is_mirrored="is_mirrored"``.

    Example:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, AddStateIndependentNormalScale
        >>> from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
        >>> net = nn.Sequential(nn.Linear(3, 2), AddStateIndependentNormalScale(2))
        >>> actor = ProbabilisticActor(TensorDictModule(net, [("observation", "x")], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True)
        >>> critic = ValueOperator(nn.Linear(3, 1), in_keys=[("observation", "x")])
        >>> loss = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=0.5)
        >>> B = 4
        >>> data = TensorDict({("observation", "x"): torch.randn(B, 3), "action": torch.randn(B, 2),
        ...     "action_log_prob": torch.randn(B), "advantage": torch.randn(B, 1),
        ...     "value_target": torch.randn(B, 1), "state_value": torch.randn(B, 1),
        ...     ("dagger", "loc"): torch.zeros(B, 2)}, [B])
        >>> out = loss(data)
        >>> total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"] + out["loss_imitation"]
        >>> total.backward()
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_critic', 'loss_entropy', 'loss_imitation', 'loss_objective']
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """ClipPPOLoss's keys plus the DAgger-network keys and the mirrored-row flag.

        Attributes:
            dagger_action: the DAgger network's sampled action stored at collection (``"kl"`` mode).
                Defaults to ``("dagger", "action")``.
            dagger_loc: the DAgger network's mean ``mu_D``. Defaults to ``("dagger", "loc")``.
            dagger_scale: the DAgger network's std ``sigma_D``. Defaults to ``("dagger", "scale")``.
            is_mirrored: bool ``[*B]`` flag of the mirrored half written by SymmetryAugment; those
                rows are left out of the imitation and mirror terms. Defaults to ``"is_mirrored"``.
            behavior_loc, behavior_scale: the actor's Gaussian stored at collection (TorchRL's
                ``"loc"`` / ``"scale"``), read only with ``return_behavior_kl=True``.
        """

        dagger_action: NestedKey = ("dagger", "action")
        dagger_loc: NestedKey = ("dagger", "loc")
        dagger_scale: NestedKey = ("dagger", "scale")
        is_mirrored: NestedKey = "is_mirrored"
        behavior_loc: NestedKey = "loc"
        behavior_scale: NestedKey = "scale"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _schedulable_buffers = frozenset({"teacher_loss_coef", "mirror_loss_coeff"})

    def __init__(
        self,
        actor_network=None,
        critic_network=None,
        *,
        dagger_network: TensorDictModuleBase | None = None,
        teacher_coef_mode: str = "kl",
        teacher_loss_coef: float | None = None,
        huber_delta: float = 1.0,
        mirror_loss_coeff: float | None = None,
        mirror: MirrorOperator | None = None,
        return_student_loc: bool = False,
        return_behavior_kl: bool = False,
        **kwargs,
    ):
        if teacher_coef_mode not in TEACHER_COEF_MODES:
            raise ValueError(
                f"unknown teacher_coef_mode {teacher_coef_mode!r}; valid modes are {list(TEACHER_COEF_MODES)}"
            )
        if teacher_loss_coef is not None and not float(teacher_loss_coef) >= 0:
            raise ValueError(f"teacher_loss_coef must be >= 0 (or None to disable), got {teacher_loss_coef}")
        for name, value in (("teacher_loss_coef", teacher_loss_coef), ("mirror_loss_coeff", mirror_loss_coeff),
                            ("entropy_coeff", kwargs.get("entropy_coeff")), ("critic_coeff", kwargs.get("critic_coeff"))):
            _check_non_negative(name, value)
        _check_clip_epsilon(kwargs.get("clip_epsilon", 0.2))
        if (mirror_loss_coeff is None) != (mirror is None):
            raise ValueError(
                "mirror_loss_coeff and mirror must be given together (got "
                f"mirror_loss_coeff={mirror_loss_coeff!r}, mirror={type(mirror).__name__})"
            )
        if mirror is not None and not isinstance(mirror, MirrorOperator):
            raise TypeError(f"mirror must be a MirrorOperator, got {type(mirror).__name__}")
        # every ClipPPOLoss argument and default passes through untouched: a drop-in replacement
        super().__init__(actor_network, critic_network, **kwargs)
        device = next(iter(self.buffers())).device  # ClipPPOLoss's clip_epsilon buffer(s)
        self.teacher_coef_mode = teacher_coef_mode
        # kept out of the module tree on purpose: its parameters belong to the DAgger optimizer
        self.__dict__["dagger_network"] = dagger_network
        self.huber = SmoothL2Loss(huber_delta, reduction="none")
        self.register_coeff_buffer(
            "teacher_loss_coef",
            None if teacher_loss_coef is None else float(teacher_loss_coef),
            device=device,
            dtype=torch.float32,
        )
        self.register_coeff_buffer(
            "mirror_loss_coeff",
            None if mirror_loss_coeff is None else float(mirror_loss_coeff),
            device=device,
            dtype=torch.float32,
        )
        self.mirror = mirror
        self.return_student_loc = bool(return_student_loc)
        self.return_behavior_kl = bool(return_behavior_kl)
        self._student_dist = None
        self._in_keys = None
        self._out_keys = None
        self._warned_nonfinite: set = set()
        self._warned_time_breaks = False

    def __setattr__(self, name: str, value) -> None:
        # ``loss.teacher_loss_coef = 5.0`` after construction is checked like the constructor's argument
        if name in _NON_NEGATIVE and isinstance(value, numbers.Real) and "_buffers" in self.__dict__:
            _check_non_negative(name, value)
            if name not in self._buffers and self.__dict__.get(name, 0) is None:
                raise ValueError(
                    f"MMPPOLoss {name} is disabled (None at construction), so setting it to {value} would do "
                    f"nothing; build the loss with {name}=<a number> to enable the term"
                )
        super().__setattr__(name, value)

    # ----------------------------------------------------------------------------------- keys
    @property
    def imitation_enabled(self) -> bool:
        return self.__dict__.get("_buffers", {}).get("teacher_loss_coef") is not None

    def _set_in_keys(self):
        super()._set_in_keys()
        mode = self.__dict__.get("teacher_coef_mode")
        if mode is None or not self.imitation_enabled:
            return
        keys = list(self._in_keys)
        net = self.__dict__.get("dagger_network")
        if net is not None and mode != "kl":
            needed = list(net.in_keys)
        else:
            needed = [getattr(self.tensor_keys, name) for name in _MODE_KEYS[mode]]
        for key in needed:
            if key not in keys:
                keys.append(key)
        self._in_keys = keys

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = list(super().out_keys)
            if self.imitation_enabled:
                keys.extend(["loss_imitation", "imitation"])
            if self.mirror is not None:
                keys.append("loss_mirror")
            if self.return_behavior_kl:
                keys.append("kl_gaussian")
            if self.return_student_loc:
                keys.append("student_loc")
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    # -------------------------------------------------------------------------------- forward
    def _log_weight(self, tensordict: TensorDictBase, adv_shape: torch.Size):
        # keep the current-policy distribution ClipPPOLoss builds for the ratio, so the
        # imitation term reuses it instead of running the actor a second time
        out = super()._log_weight(tensordict, adv_shape)
        self._student_dist = out[1]
        return out

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._student_dist = None
        self._check_advantage(tensordict)
        self._check_estimator_input(tensordict)
        try:
            td_out = super().forward(tensordict)
            dist = self._student_dist
        finally:
            self._student_dist = None
        if not (self.imitation_enabled or self.mirror is not None or self.return_behavior_kl):
            self._warn_nonfinite(tensordict, td_out)
            return td_out  # plain ClipPPOLoss: nothing else is read from the input
        rows = self._used_rows(tensordict)
        if self.return_behavior_kl:
            td_out.set("kl_gaussian", self._behavior_kl(tensordict, dist, rows))
        if self.imitation_enabled:
            per_sample = self._imitation_per_sample(tensordict, dist, rows)
            l_imit = masked_mean(per_sample, rows)
            if self.reduction == "none":
                term = per_sample if rows is None else torch.where(rows, per_sample, torch.zeros_like(per_sample))
            else:
                term = l_imit
            td_out.set("loss_imitation", self.teacher_loss_coef * term)
            td_out.set("imitation", l_imit.detach())
        if self.mirror is not None:
            td_out.set("loss_mirror", self.mirror_loss_coeff * self._mirror_loss(tensordict, rows, dist))
        if self.return_student_loc:
            td_out.set("student_loc", gaussian_loc_scale(dist)[0].detach())
        self._warn_nonfinite(tensordict, td_out)
        return td_out

    def _check_advantage(self, tensordict: TensorDictBase) -> None:
        key = self.tensor_keys.advantage
        adv = tensordict.get(key, None)
        if adv is None:
            return
        expected = (*tensordict.batch_size, 1)
        if adv.ndim == len(expected) and tuple(adv.shape) != expected:
            raise ValueError(
                f"{key!r} has shape {tuple(adv.shape)}; expected the batch shape + (1,) = {expected} (one "
                "advantage per sample), which the PPO ratio would otherwise broadcast against"
            )

    def _check_estimator_input(self, tensordict: TensorDictBase) -> None:
        """Without an advantage in the batch ClipPPOLoss runs the value estimator on it: name the ``next``
        entries it would miss (TorchRL fails on a ``None`` there) and warn once when the batch's time
        dimension is not a trajectory (a shuffled mini-batch), where GAE's recursion mixes unrelated steps."""
        if self.critic_network is None or tensordict.get(self.tensor_keys.advantage, None) is not None:
            return  # a stored advantage is used as is; without a critic ClipPPOLoss raises its own error
        estimator = self.value_estimator
        missing = missing_next_entries(estimator, tensordict)
        if missing:
            raise KeyError(
                f"MMPPOLoss: the batch has no {self.tensor_keys.advantage!r}, so its value estimator "
                f"({type(estimator).__name__}) computes it, and that needs {missing}, which the batch lacks: pass the "
                "rollout with its 'next' entries, or set the advantage first (loss.value_estimator(rollout))"
            )
        if self._warned_time_breaks or isinstance(estimator, TD0Estimator):  # TD(0) reads one step at a time
            return
        breaks, steps = time_breaks(estimator, tensordict)
        if breaks:
            self._warned_time_breaks = True
            warnings.warn(
                f"MMPPOLoss: the batch has no {self.tensor_keys.advantage!r}, so its value estimator "
                f"({type(estimator).__name__}) computes it along the batch's time dim, but at {breaks} of "
                f"{steps} steps that did not end an episode the next observation is not the following step's (a "
                "shuffled or concatenated mini-batch?): the advantage mixes unrelated steps. Compute it on the whole "
                "rollout before splitting it (loss.value_estimator(rollout)), as the trainer does",
                RuntimeWarning, stacklevel=3)

    def _warn_nonfinite(self, tensordict: TensorDictBase, td_out: TensorDictBase) -> None:
        """One check of the loss terms; when one is not finite, warn once per input key that holds NaN/inf."""
        terms = [v.detach() for k, v in td_out.items() if isinstance(k, str) and k.startswith("loss_")]
        if not terms or bool(torch.stack([t.float().sum() for t in terms]).isfinite().all()):
            return
        culprits = []
        stored = [getattr(self.tensor_keys, name) for name in ("advantage", "value_target")]
        for key in dict.fromkeys([*self.in_keys, *stored]):
            value = tensordict.get(key, None)
            if torch.is_tensor(value) and value.is_floating_point():
                bad = int((~torch.isfinite(value)).sum())
                if bad:
                    culprits.append(key)
                    if key not in self._warned_nonfinite:
                        self._warned_nonfinite.add(key)
                        warnings.warn(f"MMPPOLoss: input {key!r} holds {bad} non-finite value(s) of "
                                      f"{value.numel()}, so the loss is not finite", RuntimeWarning, stacklevel=3)
        if not culprits and "<parameters>" not in self._warned_nonfinite:
            self._warned_nonfinite.add("<parameters>")
            warnings.warn("MMPPOLoss: the loss is not finite although every input is: the actor's or critic's "
                          "parameters or outputs are (the training diverged; lower the learning rate)",
                          RuntimeWarning, stacklevel=3)

    def _used_rows(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """Bool mask ``[*B]`` of the rows the imitation / mirror terms use (``None``: all of them)."""
        rows = None
        keys = [self.tensor_keys.is_mirrored, *self._loss_mask_keys()]
        for i, key in enumerate(keys):
            value = batch_mask(tensordict, key)
            if value is not None:
                value = ~value if i == 0 else value
                rows = value if rows is None else rows & value
        return rows

    def _behavior_kl(self, tensordict: TensorDictBase, dist: D.Distribution, rows) -> torch.Tensor:
        keys = self.tensor_keys
        old_loc, old_scale = tensordict.get(keys.behavior_loc, None), tensordict.get(keys.behavior_scale, None)
        if old_loc is None or old_scale is None:
            raise KeyError(
                f"MMPPOLoss(return_behavior_kl=True) needs the behaviour Gaussian {keys.behavior_loc!r} and "
                f"{keys.behavior_scale!r} stored at collection; rename them with set_keys(behavior_loc=..., "
                "behavior_scale=...) or build the loss with return_behavior_kl=False"
            )
        loc, scale = gaussian_loc_scale(dist)
        if old_loc.shape != loc.shape or old_scale.shape != scale.shape:
            raise ValueError(
                f"stored {keys.behavior_loc!r} / {keys.behavior_scale!r} have shapes "
                f"{tuple(old_loc.shape)} / {tuple(old_scale.shape)}, the actor's Gaussian {tuple(loc.shape)}"
            )
        with torch.no_grad():
            return masked_mean(gaussian_kl(old_loc, old_scale, loc, scale), rows)

    def _read(self, tensordict: TensorDictBase, name: str, source: str = "the input TensorDict"):
        key = getattr(self.tensor_keys, name)
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"MMPPOLoss with teacher_coef_mode={self.teacher_coef_mode!r} needs the key {key!r} "
                f"(tensor_keys.{name}) in {source}; rename it with set_keys({name}=...) if it lives elsewhere"
            )
        return value.detach()

    def _dagger_gaussian(self, tensordict: TensorDictBase, rows: torch.Tensor | None):
        """``(mu_D, sigma_D)`` on all rows; sigma_D is ``None`` for the modes that do not need it."""
        needs_scale = self.teacher_coef_mode == "original_kl"
        net = self.dagger_network
        if net is None:
            loc = self._read(tensordict, "dagger_loc")
            return loc, self._read(tensordict, "dagger_scale") if needs_scale else None
        # run the DAgger network only on the rows the term uses, then scatter back
        sub = tensordict if rows is None else tensordict[rows]
        with torch.no_grad(), eval_mode(net):
            out = net(sub.select(*net.in_keys, strict=False).copy())
        source = "the dagger_network's output"
        loc_rows = self._read(out, "dagger_loc", source)
        scale_rows = self._read(out, "dagger_scale", source) if needs_scale else None
        if rows is None:
            return loc_rows, scale_rows
        loc = loc_rows.new_zeros(*tensordict.batch_size, *loc_rows.shape[sub.batch_dims:])
        loc[rows] = loc_rows
        scale = None
        if needs_scale:
            scale = torch.ones_like(loc)
            scale[rows] = scale_rows
        return loc, scale

    def _imitation_per_sample(self, tensordict, dist: D.Distribution, rows) -> torch.Tensor:
        """Per-sample ``L_imit`` of shape ``[*B]`` (spec section 3); gradient into the actor only."""
        mode = self.teacher_coef_mode
        if mode == "kl":
            action = self._read(tensordict, "dagger_action")
            try:
                shape = gaussian_loc_scale(dist)[0].shape
            except TypeError:  # not a Gaussian actor: its sample shape is the action shape
                shape = dist.sample().shape
            if action.shape != shape:
                raise ValueError(
                    f"{self.tensor_keys.dagger_action!r} has shape {tuple(action.shape)} but the student's actions "
                    f"have shape {tuple(shape)} (batch + action dims): it would broadcast into a wrong loss"
                )
            log_prob = dist.log_prob(action)
            if log_prob.shape == action.shape:  # a plain (non-Independent) Normal
                log_prob = log_prob.sum(-1)
            return -log_prob
        loc_s, scale_s = gaussian_loc_scale(dist)
        loc_d, scale_d = self._dagger_gaussian(tensordict, rows)
        if loc_d.shape != loc_s.shape:
            raise ValueError(
                f"{self.tensor_keys.dagger_loc!r} has shape {tuple(loc_d.shape)} but the student's "
                f"loc has shape {tuple(loc_s.shape)}"
            )
        if mode == "original_kl":
            return gaussian_kl(loc_d, scale_d, loc_s, scale_s)
        if mode == "norm":
            return torch.linalg.vector_norm(loc_s - loc_d, dim=-1)
        if mode == "mse":
            return (loc_s - loc_d).pow(2).mean(-1)
        return self.huber(loc_s, loc_d).mean(-1)

    def _mirror_loss(self, tensordict: TensorDictBase, rows: torch.Tensor | None, dist) -> torch.Tensor:
        sub = tensordict if rows is None else tensordict[rows]
        if sub.numel() == 0:
            return self.mirror_loss_coeff.new_zeros(())
        # the target M_a mu(o) comes from the ratio's forward pass: only the mirrored pass is new
        loc = gaussian_loc_scale(dist)[0]
        target_loc = loc if rows is None else loc[rows]
        with (
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False)
            if self.functional
            else contextlib.nullcontext()
        ):
            return mirror_loss(self.actor_network, sub, self.mirror, target_loc=target_loc)
