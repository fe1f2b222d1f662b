"""The DAgger network: a frozen copy of the stage-1 policy with trainable LoRA adapters."""
from __future__ import annotations

import copy
from typing import Iterable, Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import ProbabilisticActor

from torchrl_mmppo.modules.lora import ATTENTION_PROJECTIONS, LoRALinear, inject_lora
from torchrl_mmppo.modules.mm_transformer import MMTransformer

__all__ = ["make_dagger_network", "default_lora_targets", "DaggerParams", "DAggerInputCache", "input_layer"]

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


class DaggerParams(TensorDictModuleBase):
    """Runs a (copied) parameter network and files its outputs under ``("dagger", ...)``.

    The body runs on a shallow selection of the input, so nothing it writes (the student's
    ``loc``/``scale``, intermediate keys) lands in the caller's tensordict except the renamed
    distribution parameters.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> body = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["x"], out_keys=["loc"])
        >>> td = DaggerParams(body, {"loc": ("dagger", "loc")})(TensorDict(x=torch.randn(4, 3), batch_size=[4]))
        >>> sorted(td.keys(True, True), key=str)
        [('dagger', 'loc'), 'x']
    """

    def __init__(self, body: TensorDictModuleBase, keys: Mapping[NestedKey, NestedKey]):
        super().__init__()
        self.body = body
        self.keys = dict(keys)
        self.in_keys = list(body.in_keys)
        self.out_keys = list(self.keys.values())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.body(tensordict.select(*self.in_keys, strict=False))
        for source, target in self.keys.items():
            tensordict.set(target, out.get(source))
        return tensordict


def _split_actor(actor) -> tuple[TensorDictModuleBase, ProbabilisticTensorDictModule]:
    """(deep copy of the modules computing the distribution parameters, the distribution module)."""
    modules = list(actor.module) if isinstance(actor, ProbabilisticTensorDictSequential) else []
    if len(modules) < 2 or not isinstance(modules[-1], ProbabilisticTensorDictModule):
        raise TypeError(
            "make_dagger_network expects a ProbabilisticActor (modules computing the distribution "
            "parameters, then the distribution module), as make_actor builds; got "
            f"{type(actor).__name__} with modules {[type(m).__name__ for m in modules]}"
        )
    det = copy.deepcopy(modules[:-1])  # one deepcopy: parameters shared among them stay shared
    body = det[0] if len(det) == 1 else TensorDictSequential(*det)
    return body, modules[-1]


def make_dagger_network(
    actor: ProbabilisticTensorDictSequential,
    *,
    r: int = 8,
    alpha: float = 16,
    dropout: float = 0.05,
    target_modules: Iterable[str] | None = None,
) -> ProbabilisticActor:
    """The DAgger network pi_D of DAgger-MMPPO (spec sections 1 and 4) from a stage-1 actor.

    A deep copy of the modules of ``actor`` that compute the distribution parameters (so no
    storage is shared with the student, which keeps training from the same weights), with LoRA
    adapters injected and every other parameter frozen, the copied log-std included. It reads the
    actor's in_keys and writes ``("dagger", <distribution keyword>)``, i.e. ``("dagger", "loc")``
    and ``("dagger", "scale")``, plus ``("dagger", "action")`` (sampled when the exploration type
    is RANDOM, as in a collector; the mean otherwise), and no log-prob. Intermediate keys of the
    copy never reach the caller's tensordict. Run it after the student in a collector policy:
    ``TensorDictSequential(student, dagger)``.

    It is returned in eval mode (LoRA dropout off), so the mean stored at collection is the
    deterministic function that ``MMPPOLoss`` recomputes; ``DAggerLoRALoss`` switches it to train
    mode (dropout on) for its own forward only.

    Args:
        actor: a ``ProbabilisticActor`` (e.g. from :func:`~torchrl_mmppo.modules.make_actor`):
            modules writing the distribution parameters, then the distribution module.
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
    body, dist_module = _split_actor(actor)
    targets = default_lora_targets(body) if target_modules is None else tuple(target_modules)
    inject_lora(body, r=r, alpha=alpha, dropout=dropout, target_modules=targets)
    renamed = {}
    dist_in_keys = {}
    for dist_key, td_key in zip(dist_module.dist_keys, dist_module.in_keys):
        if td_key not in body.out_keys:
            raise TypeError(
                f"make_dagger_network: the distribution reads {td_key!r}, which the parameter modules "
                f"do not write (they write {list(body.out_keys)})"
            )
        renamed[td_key] = (DAGGER_GROUP, dist_key)
        dist_in_keys[dist_key] = renamed[td_key]
    dagger = ProbabilisticActor(
        DaggerParams(body, renamed),
        in_keys=dist_in_keys,
        out_keys=[(DAGGER_GROUP, "action")],
        distribution_class=dist_module.distribution_class,
        distribution_kwargs=copy.deepcopy(dist_module.distribution_kwargs),
        return_log_prob=False,
        default_interaction_type=dist_module.default_interaction_type,
    )
    return dagger.eval()


def input_layer(dagger_network: TensorDictModuleBase) -> LoRALinear | None:
    """The LoRA layer of ``dagger_network`` that reads the network's input, or None.

    That is the first layer of an MLP backbone (``make_actor(backbone="mlp")`` copied by
    :func:`make_dagger_network`). A transformer backbone has none: its adapters sit on the attention
    projections, behind the token embeddings.

    Example:
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl_mmppo.modules import make_actor
        >>> spec = Composite(observation=Composite(q=Unbounded(shape=(8,))))
        >>> dagger = make_dagger_network(make_actor(spec, Bounded(-1, 1, shape=(3,)), hidden_sizes=(16,)))
        >>> input_layer(dagger).in_features
        8
    """
    from torchrl_mmppo.modules.builders import GaussianPolicyNet, TermMLP

    params = next((m for m in dagger_network.modules() if isinstance(m, DaggerParams)), None)
    net = getattr(getattr(params, "body", None), "module", None)
    if isinstance(net, GaussianPolicyNet):
        net = net.backbone
    if not isinstance(net, TermMLP):
        return None
    first = net.mlp[0]
    return first if isinstance(first, LoRALinear) else None


class _BaseOutput(Exception):
    """Carries the input layer's base output out of a forward that need not go further."""

    def __init__(self, value: torch.Tensor):
        super().__init__()
        self.value = value


class DAggerInputCache(TensorDictModuleBase):
    """Writes the frozen half of the DAgger network's input layer, ``base(x)``, over a whole batch.

    In the update the DAgger network's input layer computes ``base(x) + scaling * B A x`` on every
    mini-batch of every epoch, and ``base`` is frozen: for the input layer of an MLP backbone it is
    the largest matmul of the DAgger network's forward, and the same in every epoch. This module
    computes it once per batch and writes it under ``out_key`` (:meth:`compute` returns it instead);
    :class:`~torchrl_mmppo.objectives.DAggerLoRALoss` finds it in the mini-batch and gives it to the
    layer instead of recomputing it (the adapter is still computed, with its dropout). The trainer
    gathers each mini-batch's rows of it by the replay buffer's ``"index"``.

    The batch is computed in chunks of ``chunk_size`` rows, the mini-batch size: a matmul's result
    for a row can depend on how many rows it is computed with (BLAS kernels for very small batches
    sum in another order), so the cache is computed at the mini-batches' own size (the last chunk
    is the batch's last ``chunk_size`` rows, overlapping the one before). The loss still compares the
    cache with a fresh computation, bit for bit, on the first mini-batch of each shape before it
    relies on it. The network runs in eval mode under ``no_grad`` up to that layer only (no
    dropout, so no random numbers drawn).

    Args:
        dagger_network: from :func:`make_dagger_network` with an MLP backbone (:func:`input_layer`).
        chunk_size: rows per chunk, the mini-batch size (> 0).
        out_key: where to write it; :class:`DAggerLoRALoss` reads ``("dagger", "input_base")``.

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl_mmppo.modules import make_actor
        >>> spec = Composite(observation=Composite(q=Unbounded(shape=(32, 8)), shape=(32,)), shape=(32,))
        >>> dagger = make_dagger_network(make_actor(spec, Bounded(-1, 1, shape=(32, 3)), hidden_sizes=(16,)))
        >>> batch = DAggerInputCache(dagger, chunk_size=16)(spec.rand())
        >>> batch["dagger", "input_base"].shape
        torch.Size([32, 16])
    """

    def __init__(self, dagger_network: TensorDictModuleBase, *, chunk_size: int,
                 out_key: NestedKey = (DAGGER_GROUP, "input_base")):
        super().__init__()
        layer = input_layer(dagger_network)
        if layer is None:
            raise TypeError(
                "DAggerInputCache needs a DAgger network whose input layer is a LoRA layer (an MLP backbone, "
                "from make_dagger_network); a transformer's adapters read token embeddings, not the input"
            )
        if not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"DAggerInputCache: chunk_size must be a positive int (the mini-batch size), got {chunk_size!r}")
        self.params = next(m for m in dagger_network.modules() if isinstance(m, DaggerParams))
        self.__dict__["layer"] = layer  # part of the DAgger network, not a submodule of the cache
        self.chunk_size = chunk_size
        self.in_keys = list(self.params.in_keys)
        self.out_keys = [out_key]

    def _chunk(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``base(x)`` for the rows of ``tensordict`` in one call."""

        def stop(module, args, output):
            raise _BaseOutput(output)

        hook = self.layer.base.register_forward_hook(stop)
        was_training = [(m, m.training) for m in self.params.modules()]
        self.params.eval()
        try:
            with torch.no_grad():
                self.params.body(tensordict.select(*self.in_keys, strict=False))
        except _BaseOutput as done:
            return done.value
        finally:
            hook.remove()
            for m, flag in was_training:
                m.training = flag
        raise RuntimeError("DAggerInputCache: the DAgger network's forward never called its input layer")

    def compute(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``base(x)`` over the batch, ``[*tensordict.shape, out_features]``, in chunks of ``chunk_size`` rows."""
        flat = tensordict.reshape(-1)
        rows, size = flat.shape[0], self.chunk_size
        last = max(rows - size, 0)
        out = None
        for start in sorted({*range(0, last, size), last}):
            chunk = self._chunk(flat[start:start + size])
            if out is None:
                out = chunk.new_empty((rows, *chunk.shape[1:]))
            out[start:start + chunk.shape[0]] = chunk
        return out.reshape(*tensordict.shape, *out.shape[1:])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.out_keys[0], self.compute(tensordict))
