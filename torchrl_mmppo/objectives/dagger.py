"""DAggerLoRALoss: pull the DAgger network's mean toward the student's (spec section 4)."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_mmppo.modules.dagger import input_layer
from torchrl_mmppo.objectives.mmppo import SmoothL2Loss
from torchrl_mmppo.objectives.utils import batch_mask, train_mode

__all__ = ["DAggerLoRALoss"]

REDUCTIONS = ("mean", "sum", "none")


def _unique(keys):
    out = []
    for k in keys:
        if k not in out:
            out.append(k)
    return out


def _dist_params(network: TensorDictModuleBase, tensordict: TensorDictBase) -> TensorDictBase:
    """The network's distribution parameters (no sampling) on a shallow selection of the input."""
    td = tensordict.select(*network.in_keys, strict=False)
    missing = [k for k in network.in_keys if k not in td.keys(True)]
    if missing:
        raise KeyError(f"DAggerLoRALoss: the input lacks {missing} read by {type(network).__name__}")
    if hasattr(network, "get_dist_params"):
        return network.get_dist_params(td)
    return network(td)


def _read(tensordict: TensorDictBase, key: NestedKey, network: TensorDictModuleBase) -> torch.Tensor:
    value = tensordict.get(key, default=None)
    if value is None:
        raise KeyError(
            f"DAggerLoRALoss: {type(network).__name__} did not write {key!r} (it writes "
            f"{list(network.out_keys)}); rename with loss.set_keys(...)"
        )
    return value


class DAggerLoRALoss(LossModule):
    """The DAgger loss of DAgger-MMPPO: the DAgger network's mean follows the student's.

    With ``rho = teacher_coef``, ``mu_D`` the DAgger network's mean (computed with gradient) and
    ``mu_S`` the student's (computed under ``no_grad``), both recomputed on the batch::

        loss_dagger = SmoothL2(delta)(mu_D, sg(rho * mu_D + (1 - rho) * mu_S))

    averaged over all elements; SmoothL2(x) = 0.5 x^2 if |x| < delta else delta (|x| - delta/2),
    i.e. the Huber loss of ``(1 - rho)(mu_D - mu_S)``. ``rho = 1`` gives zero loss and zero gradient.
    Rows whose ``is_mirrored`` entry is True (symmetry augmentation) are left out; TorchRL's
    validity masks (``loss_mask_key``) apply as in every TorchRL loss. Gradients reach only the
    DAgger network's trainable parameters (its LoRA adapters with
    :func:`~torchrl_mmppo.modules.make_dagger_network`). The DAgger network runs in train mode
    here (LoRA dropout on, the adapters' regulariser; its modes are restored after), while
    ``make_dagger_network`` hands it out in eval mode for collection. The loss
    owns no optimizer: give the caller's AdamW ``lora_parameters(dagger_network)`` (spec:
    ``teacher_lr`` 5e-4). The student is held for its forward only and is not a submodule, so
    ``loss.parameters()`` are the DAgger network's and ``loss.to(device)`` does not move the student.

    Keys (``set_keys``): ``dagger_loc`` (``("dagger", "loc")``, written by the DAgger network),
    ``loc`` (``"loc"``, written by the student), ``is_mirrored`` (``"is_mirrored"``, optional) and
    ``student_loc`` (``"student_loc"``, optional): when the input holds it, it is taken as ``mu_S``
    and the student is not run. :class:`~torchrl_mmppo.objectives.MMPPOLoss` with
    ``return_student_loc=True`` outputs exactly this from the forward pass it runs anyway, so a loop
    that puts it into the mini-batch saves one student forward per mini-batch; the two losses then
    touch disjoint parameters and one ``backward()`` of their sum serves both optimizers.
    ``input_base`` (``("dagger", "input_base")``, optional) is the frozen half of the DAgger network's
    input layer as :class:`~torchrl_mmppo.modules.DAggerInputCache` writes it once per batch; when the
    input holds it the layer takes it instead of recomputing it. The first batch of each shape is
    computed afresh and compared with it bit for bit; a mismatch is warned about and the cache ignored
    for that shape, so the loss, its gradients and the random numbers drawn are those without it.
    Returns ``loss_dagger`` and detached diagnostics ``dagger_student_distance`` (mean over rows of
    ``||mu_D - mu_S||_2``) and ``teacher_coef``.

    Args:
        dagger_network: writes ``dagger_loc`` (e.g. from ``make_dagger_network``).
        actor_network: the student; writes ``loc``. Held for its forward only (not a submodule).

    Keyword Args:
        teacher_coef: rho in [0, 1], a registered buffer (schedulable: ``loss.teacher_coef = 0.5``).
        delta: the SmoothL2 threshold (> 0).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per element, kept rows only).

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl_mmppo.modules import make_actor, make_dagger_network, lora_parameters
        >>> spec = Composite(observation=Composite(q=Unbounded(shape=(16, 8))), shape=(16,))
        >>> student = make_actor(spec, Bounded(-1, 1, shape=(16, 3)), hidden_sizes=(32,))
        >>> dagger = make_dagger_network(student, r=4)
        >>> loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=0.8)
        >>> optim = torch.optim.AdamW(lora_parameters(dagger), lr=5e-4)
        >>> with torch.no_grad():
        ...     _ = student.module[0].module.backbone.mlp[-1].bias.fill_(0.5)  # the student moves away
        >>> out = loss_fn(spec.rand())
        >>> out["loss_dagger"].backward(); optim.step(); optim.zero_grad()
        >>> sorted(out.keys())
        ['dagger_student_distance', 'loss_dagger', 'teacher_coef']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            dagger_loc: the DAgger network's mean. Defaults to ``("dagger", "loc")``.
            loc: the student's mean. Defaults to ``"loc"``.
            is_mirrored: bool ``[*B]``, True on mirrored rows (left out). Defaults to ``"is_mirrored"``.
            student_loc: the student's current mean if already computed (e.g. by MMPPOLoss with
                ``return_student_loc=True``); absent, the student runs. Defaults to ``"student_loc"``.
            input_base: the DAgger network's input layer's frozen output, from
                :class:`~torchrl_mmppo.modules.DAggerInputCache` (optional). Defaults to
                ``("dagger", "input_base")``.
        """

        dagger_loc: NestedKey = ("dagger", "loc")
        loc: NestedKey = "loc"
        is_mirrored: NestedKey = "is_mirrored"
        student_loc: NestedKey = "student_loc"
        input_base: NestedKey = ("dagger", "input_base")

    default_keys = _AcceptedKeys
    _schedulable_buffers = frozenset({"teacher_coef"})

    def __init__(
        self,
        dagger_network: TensorDictModuleBase,
        actor_network: TensorDictModuleBase,
        *,
        teacher_coef: float = 0.8,
        delta: float = 1.0,
        reduction: str = "mean",
    ):
        super().__init__()
        if not 0.0 <= float(teacher_coef) <= 1.0:
            raise ValueError(f"teacher_coef must be in [0, 1], got {teacher_coef}")
        if not delta > 0:
            raise ValueError(f"delta must be > 0, got {delta}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        self.dagger_network = dagger_network
        # Not registered as a submodule: the student belongs to MMPPOLoss and its optimizer, so
        # this loss's parameters() are the DAgger network's only (LoRA alone trainable).
        self.__dict__["actor_network"] = actor_network
        self.register_coeff_buffer("teacher_coef", float(teacher_coef), dtype=torch.get_default_dtype())
        self.delta = float(delta)
        self.smooth_l2 = SmoothL2Loss(delta, reduction="none")
        self.reduction = reduction
        # (shape, dtype) of an input_base -> whether it equalled a fresh computation
        self._input_base_checked: dict[tuple, bool] = {}

    def __setattr__(self, name: str, value) -> None:
        # ``loss.teacher_coef = 5.0`` after construction is checked like the constructor's argument
        if name == "teacher_coef" and isinstance(value, (int, float)) and not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"teacher_coef must be in [0, 1], got {value}")
        super().__setattr__(name, value)

    @property
    def functional(self) -> bool:
        """False: the networks are used as they are (no functional parameter copies)."""
        return False

    @property
    def in_keys(self) -> list[NestedKey]:
        return _unique(
            list(self.dagger_network.in_keys) + list(self.actor_network.in_keys) + [self.tensor_keys.is_mirrored]
        )

    @property
    def out_keys(self) -> list[NestedKey]:
        return ["loss_dagger", "dagger_student_distance", "teacher_coef"]

    def _kept_rows(self, tensordict: TensorDictBase) -> TensorDictBase:
        mirrored = batch_mask(tensordict, self.tensor_keys.is_mirrored)
        return tensordict if mirrored is None else tensordict[~mirrored]

    def _dagger_loc(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The DAgger network's mean, its input layer's base taken from ``input_base`` where it checks out."""
        def run():
            return _read(_dist_params(self.dagger_network, tensordict), self.tensor_keys.dagger_loc, self.dagger_network)

        given = tensordict.get(self.tensor_keys.input_base, default=None)
        if given is None:
            return run()
        layer = input_layer(self.dagger_network)
        if layer is None:
            raise ValueError(
                f"DAggerLoRALoss: the input holds {self.tensor_keys.input_base!r}, but the DAgger network has no "
                "LoRA input layer to give it to (an MLP backbone has one); drop the key"
            )
        signature = (tuple(given.shape), given.dtype)
        usable = self._input_base_checked.get(signature)
        if usable is None:  # first of its shape: compute afresh, and compare
            fresh = []
            hook = layer.base.register_forward_hook(lambda module, args, out: fresh.append(out.detach()))
            try:
                mu_d = run()
            finally:
                hook.remove()
            usable = len(fresh) == 1 and fresh[0].dtype == given.dtype and torch.equal(fresh[0], given)
            self._input_base_checked[signature] = usable
            if not usable:
                warnings.warn(
                    f"DAggerLoRALoss: {self.tensor_keys.input_base!r} differs from a fresh computation of the "
                    f"DAgger network's input layer for batches of shape {tuple(given.shape)}; it is ignored for "
                    "them (the loss is unchanged; the layer is computed on every mini-batch)", stacklevel=3,
                )
            return mu_d
        if not usable:
            return run()
        with layer.given_base_output(given):
            return run()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self._kept_rows(tensordict)
        keys = self.tensor_keys
        with train_mode(self.dagger_network):
            mu_d = self._dagger_loc(tensordict)
        mu_s, source = tensordict.get(keys.student_loc, default=None), keys.student_loc
        if mu_s is not None:
            mu_s = mu_s.detach()
        else:
            source = keys.loc
            with torch.no_grad():
                mu_s = _read(_dist_params(self.actor_network, tensordict), keys.loc, self.actor_network)
        if mu_d.shape != mu_s.shape:
            raise ValueError(
                f"DAggerLoRALoss: {self.tensor_keys.dagger_loc!r} has shape {tuple(mu_d.shape)} but "
                f"{source!r} has shape {tuple(mu_s.shape)}"
            )
        rho = self.teacher_coef.to(mu_d.dtype)
        target = (rho * mu_d + (1 - rho) * mu_s).detach()
        elementwise = self.smooth_l2(mu_d, target)
        if elementwise.numel() == 0 and self.reduction == "mean":
            loss = elementwise.sum()
        else:
            loss = self._reduce_loss(elementwise, tensordict)
        with torch.no_grad():
            distance = (mu_d - mu_s).norm(dim=-1)
            distance = distance.mean() if distance.numel() else distance.sum()
        return TensorDict(
            {"loss_dagger": loss, "dagger_student_distance": distance, "teacher_coef": rho.detach().clone()},
            batch_size=[],
        )
