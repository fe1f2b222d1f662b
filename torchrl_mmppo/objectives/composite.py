"""DAggerMMPPOLoss: MMPPOLoss and DAggerLoRALoss in one call, with outputs that sum."""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torchrl.objectives import LossModule

from torchrl_mmppo.objectives.dagger import DAggerLoRALoss
from torchrl_mmppo.objectives.mmppo import MMPPOLoss

__all__ = ["DAggerMMPPOLoss"]


class DAggerMMPPOLoss(LossModule):
    """The two losses of a DAgger-MMPPO mini-batch, composed: summing every ``loss_*`` covers both.

    Runs ``ppo_loss`` (:class:`~torchrl_mmppo.objectives.MMPPOLoss`: PPO + imitation for the
    student and critic), then, when ``dagger_update`` is True, ``dagger_loss``
    (:class:`~torchrl_mmppo.objectives.DAggerLoRALoss`) on the same mini-batch with the student mean
    ``mu_S`` taken from the PPO forward (``student_loc``): the student runs once. The output is the
    union of both outputs (``loss_objective``, ``loss_critic``, ``loss_entropy``, ``loss_imitation``
    ... and ``loss_dagger``, ``dagger_student_distance``, ``teacher_coef``). The two losses touch
    disjoint parameters, so one backward of the sum gives each optimizer its own loss's gradient.

    The gates are the losses' own state, which :meth:`~torchrl_mmppo.schedules.TeacherSchedule.apply`
    writes every iteration: ``ppo_loss.teacher_loss_coef`` (0 when imitation does not apply, so the
    term adds nothing), ``dagger_loss.teacher_coef`` (rho) and ``dagger_update``. With
    ``dagger_update`` False, ``loss_dagger`` is absent and the DAgger network gets no gradient
    (``.grad`` stays ``None``, so its optimizer's ``step()`` leaves it untouched). Both parts stay
    separate modules, each usable and testable alone; renaming keys is done on the parts
    (``loss.ppo_loss.set_keys(...)``).

    Args:
        ppo_loss: an ``MMPPOLoss`` built with ``return_student_loc=True``.
        dagger_loss: a ``DAggerLoRALoss`` whose student is ``ppo_loss``'s actor.

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl_mmppo.modules import make_actor, make_critic, make_dagger_network, lora_parameters
        >>> spec = Composite(observation=Composite(q=Unbounded(shape=(8, 5))), shape=(8,))
        >>> actor = make_actor(spec, Bounded(-1, 1, shape=(8, 3)), hidden_sizes=(16,))
        >>> critic, dagger = make_critic(spec, hidden_sizes=(16,)), make_dagger_network(actor, r=2)
        >>> loss = DAggerMMPPOLoss(
        ...     MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=1.0, return_student_loc=True),
        ...     DAggerLoRALoss(dagger, actor, teacher_coef=0.8))
        >>> td = spec.rand()
        >>> with torch.no_grad():
        ...     td = dagger(actor(td))
        >>> td.update({"advantage": torch.randn(8, 1), "value_target": torch.randn(8, 1)})  # doctest: +ELLIPSIS
        TensorDict(...)
        >>> out = loss(td)
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_critic', 'loss_dagger', 'loss_entropy', 'loss_imitation', 'loss_objective']
    """

    @dataclass
    class _AcceptedKeys:
        """No keys of its own: rename them on ``ppo_loss`` and ``dagger_loss``."""

    default_keys = _AcceptedKeys

    def __init__(self, ppo_loss: MMPPOLoss, dagger_loss: DAggerLoRALoss):
        super().__init__()
        if not isinstance(ppo_loss, MMPPOLoss):
            raise TypeError(f"ppo_loss must be an MMPPOLoss, got {type(ppo_loss).__name__}")
        if not isinstance(dagger_loss, DAggerLoRALoss):
            raise TypeError(f"dagger_loss must be a DAggerLoRALoss, got {type(dagger_loss).__name__}")
        if not ppo_loss.return_student_loc:
            raise ValueError(
                "build the MMPPOLoss with return_student_loc=True: the DAgger term takes the student mean "
                "from its forward pass instead of running the student again"
            )
        self.ppo_loss = ppo_loss
        self.dagger_loss = dagger_loss
        self.dagger_update = True

    @property
    def functional(self) -> bool:
        """False: the parts keep their own (functional or not) parameters."""
        return False

    @property
    def in_keys(self):
        keys = list(self.ppo_loss.in_keys)
        return keys + [k for k in self.dagger_loss.in_keys if k not in keys]

    @property
    def out_keys(self):
        keys = list(self.ppo_loss.out_keys)
        return keys + list(self.dagger_loss.out_keys) if self.dagger_update else keys

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.ppo_loss(tensordict)
        if self.dagger_update:
            student_key = self.dagger_loss.tensor_keys.student_loc
            mb = tensordict.clone(False).set(student_key, out.get("student_loc"))
            out.update(self.dagger_loss(mb))
        return out
