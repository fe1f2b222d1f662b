"""Deployment: export a trained policy (TorchScript / ONNX + ``policy.json``) and play it back without the training stack.

``export_policy`` (:mod:`.export`) needs the training code to read a checkpoint; ``ExportedPolicy``
(:mod:`.runtime`) and ``play`` (:mod:`.playback`) need only torch, onnxruntime for ONNX, and the env.
"""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "DeployedPolicy": ".policy",
    "InputLayout": ".policy",
    "ExportError": ".runtime",
    "ExportedPolicy": ".runtime",
    "flatten_terms": ".runtime",
    "export_policy": ".export",
    "write_export": ".export",
    "play": ".playback",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
