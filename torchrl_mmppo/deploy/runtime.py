"""Load an exported policy folder and run it: TorchScript through ``torch.jit``, ONNX through ``onnxruntime``.

Needs only torch (and onnxruntime for ONNX): no TorchRL, no training code. The folder holds the
module (``policy.pt`` or ``policy.onnx``) and ``policy.json``, which says what goes in (see
:mod:`torchrl_mmppo.deploy.export`).

Example:
    >>> policy = ExportedPolicy.load("runs/X/export")                                # doctest: +SKIP
    >>> action = policy(*policy.inputs_from(td, env.core.reference_action(1)))        # doctest: +SKIP
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

__all__ = ["ExportError", "ExportedPolicy", "METADATA", "FORMATS", "flatten_terms"]

METADATA = "policy.json"
FORMATS = {"torchscript": "policy.pt", "onnx": "policy.onnx"}


class ExportError(RuntimeError):
    """An export or an exported folder that cannot be used; the message names the problem and the fix.

    Example:
        >>> ExportedPolicy.load("no/such/export")
        Traceback (most recent call last):
        ...
        torchrl_mmppo.deploy.runtime.ExportError: 'no/such/export' holds no policy.json: export a run there first (python -m torchrl_mmppo export RUN --out no/such/export)
    """


def flatten_terms(observations: Mapping, terms: list[dict]) -> torch.Tensor:
    """``[B, D]`` float32: the terms ``terms`` (from ``policy.json``) of ``observations`` flattened and concatenated.

    ``observations`` maps a key tuple (``("observation", "joint_pos")``) to ``[B, *shape]``; a
    TensorDict of the env works as is.

    Example:
        >>> obs = {("observation", "a"): torch.ones(2, 3), ("observation", "b"): torch.zeros(2, 2, 2)}
        >>> terms = [{"key": ["observation", "a"], "shape": [3]}, {"key": ["observation", "b"], "shape": [2, 2]}]
        >>> flatten_terms(obs, terms)
        tensor([[1., 1., 1., 0., 0., 0., 0.],
                [1., 1., 1., 0., 0., 0., 0.]])
    """
    parts = []
    for term in terms:
        x = torch.as_tensor(observations[tuple(term["key"])])
        shape = tuple(term["shape"])
        if tuple(x.shape[x.ndim - len(shape):]) != shape:
            raise ValueError(f"term {tuple(term['key'])!r} has shape {tuple(x.shape)}, expected [B, {shape}]")
        parts.append(x.reshape(*x.shape[: x.ndim - len(shape)], -1).to(torch.float32))
    return torch.cat(parts, dim=-1)


class ExportedPolicy:
    """An exported policy, callable on ``torch`` tensors or numpy arrays in ``policy.json``'s input order.

    Returns the action ``[B, A]`` as a float32 torch tensor. Use :meth:`load`; :meth:`inputs_from` builds
    the inputs from the env's raw observation terms.

    Example:
        >>> import tempfile
        >>> from torchrl_mmppo.deploy import DeployedPolicy, InputLayout
        >>> from torchrl_mmppo.deploy.export import write_export
        >>> layout = InputLayout(observation=[(("observation", "q"), (3,))], action_dim=2)
        >>> out = tempfile.mkdtemp()
        >>> _ = write_export(DeployedPolicy(torch.nn.Linear(3, 2), layout, None).eval(), [torch.zeros(1, 3)], out)
        >>> policy = ExportedPolicy.load(out)
        >>> policy(*policy.inputs_from({("observation", "q"): torch.ones(5, 3)})).shape
        torch.Size([5, 2])
    """

    def __init__(self, directory: Path, metadata: dict[str, Any], run):
        self.directory = directory
        self.metadata = metadata
        self.input_names = [i["name"] for i in metadata["inputs"]]
        self._run = run

    @classmethod
    def load(cls, directory: str | Path) -> "ExportedPolicy":
        directory = Path(directory)
        meta_path = directory / METADATA
        if not meta_path.is_file():
            raise ExportError(f"{str(directory)!r} holds no {METADATA}: export a run there first "
                              f"(python -m torchrl_mmppo export RUN --out {directory})")
        metadata = json.loads(meta_path.read_text())
        fmt = metadata.get("format")
        if fmt not in FORMATS:
            raise ExportError(f"{str(meta_path)!r}: unknown format {fmt!r}; expected one of {sorted(FORMATS)}")
        path = directory / metadata["file"]
        if not path.is_file():
            raise ExportError(f"{str(path)!r} is missing: export the run again into {str(directory)!r}")
        if fmt == "torchscript":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated upstream
                module = torch.jit.load(str(path), map_location="cpu").eval()

            def run(*inputs):
                with torch.no_grad():
                    return module(*inputs)
        else:
            try:
                import onnxruntime
            except ImportError as err:
                raise ExportError("running an ONNX export needs onnxruntime: pip install "
                                  "'torchrl-mmppo[onnx]' (or play a --format torchscript export)") from err
            session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
            names = [i.name for i in session.get_inputs()]

            def run(*inputs):
                feeds = {n: x.detach().cpu().numpy() for n, x in zip(names, inputs)}
                return torch.from_numpy(session.run(None, feeds)[0])
        return cls(directory, metadata, run)

    def __call__(self, *inputs) -> torch.Tensor:
        if len(inputs) != len(self.input_names):
            raise ValueError(f"expected {len(self.input_names)} inputs {self.input_names}, got {len(inputs)}")
        tensors = []
        for spec, x in zip(self.metadata["inputs"], inputs):
            x = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
            tensors.append(x.to(torch.bool if spec["dtype"] == "bool" else torch.float32))
        return self._run(*tensors)

    def inputs_from(self, observations: Mapping, reference_action=None) -> list[torch.Tensor]:
        """The inputs, in order, from the env's raw observation terms (and the reference action when used)."""
        inputs = []
        for spec in self.metadata["inputs"]:
            name = spec["name"]
            if "terms" in spec:
                inputs.append(flatten_terms(observations, spec["terms"]))
            elif name == "ref_mask":
                inputs.append(torch.as_tensor(observations["ref_mask"]).reshape(-1).to(torch.bool))
            elif name == "reference_action":
                if reference_action is None:
                    raise ValueError("this policy outputs a residual around the reference action: pass "
                                     "reference_action (see policy.json, 'reference_action')")
                inputs.append(torch.as_tensor(reference_action, dtype=torch.float32))
        return inputs
