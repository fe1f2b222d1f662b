"""Networks: MMTransformer, actor/critic builders, LoRA, the DAgger network, the AMP discriminator."""
import importlib

_EXPORTS = {
    "MMTransformer": ".mm_transformer",
    "make_actor": ".builders",
    "make_critic": ".builders",
    "LoRALinear": ".lora",
    "inject_lora": ".lora",
    "lora_parameters": ".lora",
    "merge_lora": ".lora",
    "make_dagger_network": ".dagger",
    "Discriminator": ".discriminator",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
