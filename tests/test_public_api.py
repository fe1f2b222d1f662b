"""The names the issues promise are importable from their documented subpackages."""
import importlib

import pytest

PUBLIC = {
    "torchrl_mmppo.objectives": [
        "MMPPOLoss", "SmoothL2Loss", "L2Loss", "DAggerLoRALoss", "DAggerMMPPOLoss", "AMPLoss", "style_reward",
        "ReuseValueGAE",
    ],
    "torchrl_mmppo.modules": [
        "MMTransformer", "make_actor", "make_critic", "LoRALinear", "inject_lora", "lora_parameters",
        "merge_lora", "make_dagger_network", "Discriminator",
    ],
    "torchrl_mmppo.transforms": ["RNDTransform", "SymmetryAugment", "StyleRewardTransform", "PackTensors"],
    "torchrl_mmppo.envs": ["HumanoidMimicEnv", "MotionLibrary", "MirrorOperator", "TermMirror", "cmu_humanoid_mirror"],
    "torchrl_mmppo.training": ["TrainConfig", "StageTrainer", "CheckpointManager", "train_run"],
    "torchrl_mmppo.deploy": ["export_policy", "write_export", "ExportedPolicy", "DeployedPolicy", "InputLayout",
                             "ExportError", "play"],
}


@pytest.mark.parametrize("package", sorted(PUBLIC))
def test_public_names_resolve(package):
    module = importlib.import_module(package)
    for name in PUBLIC[package]:
        obj = getattr(module, name)
        assert obj.__module__.startswith(package), (name, obj.__module__)
        assert name in module.__all__ and name in dir(module)


def test_unknown_name_is_an_attribute_error():
    module = importlib.import_module("torchrl_mmppo.objectives")
    with pytest.raises(AttributeError, match="NoSuchLoss"):
        module.NoSuchLoss


def test_star_import_exports_the_losses():
    namespace = {}
    exec("from torchrl_mmppo.objectives import *", namespace)
    assert {"MMPPOLoss", "DAggerLoRALoss", "AMPLoss"} <= set(namespace)


def test_public_classes_have_docstring_examples():
    for package, names in PUBLIC.items():
        module = importlib.import_module(package)
        for name in names:
            obj = getattr(module, name)
            if isinstance(obj, type):
                assert obj.__doc__ and ">>>" in obj.__doc__, f"{package}.{name} has no runnable example"
