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
import math
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

__all__ = ["ExportError", "ExportedPolicy", "METADATA", "FORMATS", "EMBEDDED_INPUTS", "flatten_terms", "check_inputs"]

METADATA = "policy.json"
FORMATS = {"torchscript": "policy.pt", "onnx": "policy.onnx"}
#: the inputs of ``policy.json`` as exported, stored inside the module file too (a TorchScript extra file,
#: an ONNX metadata entry), so that loading can tell an edited ``policy.json`` from the module's own layout
EMBEDDED_INPUTS = "policy_inputs.json"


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


def check_inputs(inputs, meta_path: Path, embedded: list | None, sizes: Mapping[str, int], module_path: Path) -> None:
    """``policy.json``'s ``inputs`` against themselves and the exported module; :class:`ExportError` naming
    the file, the input and the term otherwise.

    Each term's ``size`` must be the product of its ``shape`` and start where the previous one ended, the
    terms must fill the input's ``shape``; and the whole must be what the module was exported with:
    ``embedded`` (the exported ``inputs``, stored in the module file), or for an older export only
    ``sizes`` (the module's width of each flat input).

    Example:
        >>> terms = [{"key": ["observation", "q"], "offset": 0, "size": 4, "shape": [4]}]
        >>> good = [{"name": "observation", "dtype": "float32", "shape": ["B", 4], "terms": terms}]
        >>> check_inputs(good, Path("policy.json"), good, {}, Path("policy.pt"))
        >>> edited = [{**good[0], "shape": ["B", 5], "terms": [{**terms[0], "size": 5, "shape": [5]}]}]
        >>> check_inputs(edited, Path("policy.json"), good, {}, Path("policy.pt"))
        Traceback (most recent call last):
        ...
        torchrl_mmppo.deploy.runtime.ExportError: 'policy.json': term ('observation', 'q') of input 'observation' has shape [5] but 'policy.pt' was exported for shape [4]: restore policy.json, or export the run again (python -m torchrl_mmppo export RUN --out DIR)
    """
    fix = "restore policy.json, or export the run again (python -m torchrl_mmppo export RUN --out DIR)"
    where = f"{str(meta_path)!r}:"
    if not isinstance(inputs, list) or not all(isinstance(i, dict) and "name" in i for i in inputs):
        raise ExportError(f"{where} 'inputs' must be a list of inputs with a name each, got {inputs!r}: {fix}")
    for spec in inputs:
        try:
            _check_terms(spec, where, fix)
        except (KeyError, TypeError, IndexError) as err:
            raise ExportError(f"{where} input {spec['name']!r} is malformed (no or a bad {err}): {fix}") from None
    if embedded is not None:
        _compare(inputs, embedded, where, str(module_path), fix)
        return
    for spec in inputs:
        width = spec["shape"][1] if len(spec["shape"]) > 1 else None
        if spec["name"] in sizes and width != sizes[spec["name"]]:
            raise ExportError(f"{where} input {spec['name']!r} has shape {spec['shape']} but {str(module_path)!r} "
                              f"takes {sizes[spec['name']]} values there: {fix}")


def _check_terms(spec: dict, where: str, fix: str) -> None:
    """One input's terms are contiguous, each ``size`` the product of its ``shape``, and fill the input."""
    offset = 0
    for term in spec.get("terms", []):
        key, size = tuple(term["key"]), math.prod(term["shape"])
        if term["size"] != size or term["offset"] != offset:
            raise ExportError(f"{where} term {key!r} of input {spec['name']!r} has shape {term['shape']} (size {size}) "
                              f"at offset {offset}, but says size {term['size']} at offset {term['offset']}: {fix}")
        offset += size
    if "terms" in spec and list(spec["shape"][1:]) != [offset]:
        raise ExportError(f"{where} input {spec['name']!r} has shape {spec['shape']} but its terms fill {offset} "
                          f"values: {fix}")


def _compare(inputs: list, embedded: list, where: str, module: str, fix: str) -> None:
    """The first difference between ``policy.json``'s inputs and the module's own, named."""
    if [i["name"] for i in inputs] != [i["name"] for i in embedded]:
        raise ExportError(f"{where} inputs {[i['name'] for i in inputs]} but {module!r} was exported for "
                          f"{[i['name'] for i in embedded]}: {fix}")
    for spec, own in zip(inputs, embedded):
        terms, own_terms = spec.get("terms", []), own.get("terms", [])
        if [t["key"] for t in terms] != [t["key"] for t in own_terms]:
            raise ExportError(f"{where} input {spec['name']!r} lists the terms {[tuple(t['key']) for t in terms]} but "
                              f"{module!r} was exported for {[tuple(t['key']) for t in own_terms]}: {fix}")
        for term, own_term in zip(terms, own_terms):
            if list(term["shape"]) != list(own_term["shape"]):
                raise ExportError(f"{where} term {tuple(term['key'])!r} of input {spec['name']!r} has shape "
                                  f"{term['shape']} but {module!r} was exported for shape {own_term['shape']}: {fix}")
        if spec.get("shape") != own.get("shape") or spec.get("dtype") != own.get("dtype"):
            raise ExportError(f"{where} input {spec['name']!r} is {spec.get('dtype')} {spec.get('shape')} but "
                              f"{module!r} was exported for {own.get('dtype')} {own.get('shape')}: {fix}")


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
        try:
            metadata = json.loads(meta_path.read_text())
        except json.JSONDecodeError as err:
            raise ExportError(f"{str(meta_path)!r} is not valid JSON ({err}): restore it, or export the run again "
                              f"(python -m torchrl_mmppo export RUN --out {directory})") from None
        fmt = metadata.get("format")
        if fmt not in FORMATS:
            raise ExportError(f"{str(meta_path)!r}: unknown format {fmt!r}; expected one of {sorted(FORMATS)}")
        path = directory / metadata["file"]
        if not path.is_file():
            raise ExportError(f"{str(path)!r} is missing: export the run again into {str(directory)!r}")
        if fmt == "torchscript":
            extra = {EMBEDDED_INPUTS: ""}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated upstream
                module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra).eval()
            embedded = json.loads(extra[EMBEDDED_INPUTS]) if extra[EMBEDDED_INPUTS] else None
            sizes = {name: int(getattr(module, buffer).numel()) for name, buffer in
                     (("observation", "observation_loc"), ("ref_observation", "ref_loc")) if hasattr(module, buffer)}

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
            stored = session.get_modelmeta().custom_metadata_map.get(EMBEDDED_INPUTS)
            embedded = json.loads(stored) if stored else None
            sizes = {i.name: i.shape[1] for i in session.get_inputs() if len(i.shape) == 2 and isinstance(i.shape[1], int)}

            def run(*inputs):
                feeds = {n: x.detach().cpu().numpy() for n, x in zip(names, inputs)}
                return torch.from_numpy(session.run(None, feeds)[0])
        check_inputs(metadata.get("inputs"), meta_path, embedded, sizes, path)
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
