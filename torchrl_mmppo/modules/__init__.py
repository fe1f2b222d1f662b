"""Networks: MMTransformer, actor/critic builders, LoRA, the DAgger network, the AMP discriminator."""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "MMTransformer": ".mm_transformer",
    "make_actor": ".builders",
    "make_critic": ".builders",
    "LoRALinear": ".lora",
    "inject_lora": ".lora",
    "lora_parameters": ".lora",
    "merge_lora": ".lora",
    "make_dagger_network": ".dagger",
    "DAggerInputCache": ".dagger",
    "Discriminator": ".discriminator",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
