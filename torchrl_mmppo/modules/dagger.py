"""The DAgger network: a frozen copy of the stage-1 policy with trainable LoRA adapters."""
from __future__ import annotations

import copy
from typing import Iterable

from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor

from torchrl_mmppo.modules.lora import ATTENTION_PROJECTIONS, inject_lora
from torchrl_mmppo.modules.mm_transformer import MMTransformer

__all__ = ["make_dagger_network", "default_lora_targets"]

DAGGER_GROUP = "dagger"


def default_lora_targets(net: nn.Module) -> tuple[str, ...]:
    """Attention projections when ``net`` holds an :class:`MMTransformer`, else every ``nn.Linear``.

    Example:
        >>> from torch import nn
        >>> default_lora_targets(nn.Sequential(nn.Linear(2, 4), nn.ELU(), nn.Linear(4, 1)))
        ('0', '2')
    """
    if any(isinstance(m, MMTransformer) for m in net.modules()):
        return ATTENTION_PROJECTIONS
    return tuple(name for name, m in net.named_modules() if isinstance(m, nn.Linear))


def _parameter_module(actor: ProbabilisticTensorDictSequential) -> TensorDictModule:
    is_sequence = isinstance(actor, ProbabilisticTensorDictSequential)
    modules = list(actor.module) if is_sequence else []
    if len(modules) != 2 or not isinstance(modules[0], TensorDictModule):
        raise TypeError(
            "make_dagger_network expects a ProbabilisticActor made of one TensorDictModule that writes "
            "the distribution parameters followed by the distribution module (as make_actor builds); "
            f"got {type(actor).__name__} with modules {[type(m).__name__ for m in modules]}"
        )
    return modules[0]


def make_dagger_network(
    actor: ProbabilisticTensorDictSequential,
    *,
    r: int = 8,
    alpha: float = 16,
    dropout: float = 0.05,
    target_modules: Iterable[str] | None = None,
) -> ProbabilisticActor:
    """The DAgger network pi_D of DAgger-MMPPO (spec sections 1 and 4) from a stage-1 actor.

    A deep copy of ``actor``'s parameter network (so no storage is shared with the student: the
    student may keep training from the same weights), with LoRA adapters injected and every other
    parameter frozen, the copied log-std included. It reads the actor's in_keys and writes
    ``("dagger", "loc")``, ``("dagger", "scale")`` and ``("dagger", "action")`` (sampled when the
    exploration type is RANDOM, as in a collector; the mean otherwise), and no log-prob. Run it
    after the student in a collector policy: ``TensorDictSequential(student, dagger)``.

    It is returned in eval mode (LoRA dropout off), so the mean stored at collection is the
    deterministic function that ``MMPPOLoss`` recomputes; ``DAggerLoRALoss`` switches it to train
    mode (dropout on) for its own forward only.

    Args:
        actor: a ``ProbabilisticActor`` as built by :func:`~torchrl_mmppo.modules.make_actor`
            (one TensorDictModule writing the distribution parameters, then the distribution).
        r, alpha, dropout: LoRA rank, alpha (scaling alpha / r) and adapter dropout.
        target_modules: names of the Linear layers to adapt; default
            :func:`default_lora_targets` (the attention projections of a transformer backbone,
            every Linear layer of an MLP backbone).

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl_mmppo.modules import make_actor, lora_parameters
        >>> spec = Composite(observation=Composite(q=Unbounded(shape=(8,))))
        >>> student = make_actor(spec, Bounded(-1, 1, shape=(3,)), hidden_sizes=(16,))
        >>> dagger = make_dagger_network(student, r=2)
        >>> td = dagger(student(spec.rand()))
        >>> td["dagger", "loc"].shape, torch.allclose(td["dagger", "loc"], td["loc"])
        (torch.Size([3]), True)
        >>> all(p.requires_grad == any(p is q for q in lora_parameters(dagger)) for p in dagger.parameters())
        True
    """
    source = _parameter_module(actor)
    dist_module = actor.module[-1]
    net = copy.deepcopy(source.module)
    targets = default_lora_targets(net) if target_modules is None else tuple(target_modules)
    inject_lora(net, r=r, alpha=alpha, dropout=dropout, target_modules=targets)

    out_keys = [(DAGGER_GROUP, key if isinstance(key, str) else key[-1]) for key in source.out_keys]
    params = TensorDictModule(net, in_keys=list(source.in_keys), out_keys=out_keys)
    renamed = {key: out for key, out in zip(source.out_keys, out_keys)}
    dist_in_keys = {}
    for dist_key, td_key in zip(dist_module.dist_keys, dist_module.in_keys):
        if td_key not in renamed:
            raise TypeError(
                f"make_dagger_network: the distribution reads {td_key!r}, which the parameter module "
                f"does not write (it writes {list(source.out_keys)})"
            )
        dist_in_keys[dist_key] = renamed[td_key]
    dagger = ProbabilisticActor(
        params,
        in_keys=dist_in_keys,
        out_keys=[(DAGGER_GROUP, "action")],
        distribution_class=dist_module.distribution_class,
        distribution_kwargs=copy.deepcopy(dist_module.distribution_kwargs),
        return_log_prob=False,
        default_interaction_type=dist_module.default_interaction_type,
    )
    return dagger.eval()
