"""Dotted ``key=value`` overrides on a tree of config dataclasses: parsing, type coercion, errors.

Generic over any nest of dataclasses (the training config uses it for ``--set`` and YAML files):
:func:`set_dotted` walks ``a.b.c`` to a field, coerces the value (often a CLI string) to the
field's annotated type and raises :class:`ConfigError` naming the key and what was expected.

Example:
    >>> from dataclasses import dataclass, field
    >>> @dataclass
    ... class Inner:
    ...     lr: float = 1e-3
    >>> @dataclass
    ... class Outer:
    ...     inner: Inner = field(default_factory=Inner)
    >>> cfg = Outer()
    >>> set_dotted(cfg, "inner.lr", "3e-4"); cfg.inner.lr
    0.0003
    >>> try:
    ...     set_dotted(cfg, "inner.steps", "4")
    ... except ConfigError as err:
    ...     print(err)
    inner.steps: unknown key 'steps' in inner; valid keys: ['lr']
"""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

import yaml

__all__ = ["ConfigError", "check", "check_choice", "is_config", "flatten", "rename_legacy_keys", "set_dotted", "yaml_problem"]


class ConfigError(ValueError):
    """An invalid configuration key or value; the message names the dotted key and the value."""


def check(ok: bool, path: str, value: Any, what: str) -> None:
    """Raise :class:`ConfigError` ``"{path}={value!r}: {what}"`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{path}={value!r}: {what}")


def check_choice(value: Any, choices, path: str) -> None:
    """``value`` must be one of ``choices``: the valid values the component itself defines."""
    check(value in choices, path, value, f"must be one of {list(choices)}")


def is_config(obj: Any) -> bool:
    return dataclasses.is_dataclass(obj) and not isinstance(obj, type)


_MAPPING_FIELDS = ("kwargs", "reward_weights")


def flatten(d: dict, prefix: str = "", *, leaves: tuple[str, ...] = _MAPPING_FIELDS) -> dict[str, Any]:
    """``{dotted key: value}`` of a nested dict; a non-empty dict is walked into unless its key ends
    with one of ``leaves`` (by default the mapping-valued fields, set as a whole by an override).

    Example:
        >>> flatten({"env": {"num_envs": 8, "reward_weights": {"alive": 0.1}}})
        {'env.num_envs': 8, 'env.reward_weights': {'alive': 0.1}}
        >>> flatten({"env": {"reward_weights": {"alive": 0.1}}}, leaves=())
        {'env.reward_weights.alive': 0.1}
    """
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and not key.endswith(leaves):
            out.update(flatten(v, key + ".", leaves=leaves))
        else:
            out[key] = v
    return out


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Convert ``value`` (possibly a string from the CLI) to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "~")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], path)
    if isinstance(value, str) and tp is not str:
        try:
            parsed = yaml.safe_load(value) if value.strip() else value
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}={value!r}: not a valid YAML value ({yaml_problem(err)})") from err
        if tp is float and isinstance(parsed, str):
            try:
                parsed = float(parsed)
            except ValueError:
                pass
        value = parsed
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{path}={value!r}: expected a boolean (true/false)")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise ConfigError(f"{path}={value!r}: expected an integer")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}={value!r}: expected a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}={value!r}: expected a string")
        return value
    if origin in (list, tuple):
        if isinstance(value, (str, int, float)):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}={value!r}: expected a list")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{path}={value!r}: expected {len(args)} values")
            return tuple(_coerce(v, a, path) for v, a in zip(value, args))
        elem = args[0] if args else Any
        items = [v if elem is Any else _coerce(v, elem, path) for v in value]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}={value!r}: expected a mapping")
        return dict(value)
    return value


# keys that were renamed: old leaf name -> (new leaf name, value converter); configs and checkpoints
# written before the rename keep loading, and the old names stay usable in overrides
_LEGACY_KEYS = {
    "env.residual_actions": ("env.action_mode",
                             lambda v, key: "reference_residual" if _coerce(v, bool, key) else "absolute"),
    "env.residual_scale": ("env.action_scale", lambda v, key: _coerce(v, float, key)),
}


def rename_legacy_keys(flat: dict[str, Any]) -> dict[str, Any]:
    """A flat ``{dotted key: value}`` mapping with renamed keys under their new names (order kept).

    Setting a key under both its old and its new name is refused, since one would silently win.

    Example:
        >>> rename_legacy_keys({"env.residual_actions": "false", "stage1.env.residual_scale": 0.5})
        {'env.action_mode': 'absolute', 'stage1.env.action_scale': 0.5}
    """
    out: dict[str, Any] = {}
    for key, value in flat.items():
        for old, (new, convert) in _LEGACY_KEYS.items():
            if key == old or key.endswith("." + old):
                renamed = key[: len(key) - len(old)] + new
                if renamed in flat:
                    raise ConfigError(f"{key} is the old name of {renamed}: set only {renamed}")
                key, value = renamed, convert(value, key)
                break
        out[key] = value
    return out


def set_dotted(cfg: Any, key: str, value: Any) -> None:
    parts = key.split(".")
    obj: Any = cfg
    for i, part in enumerate(parts):
        if not is_config(obj):
            raise ConfigError(f"{key}: {'.'.join(parts[:i])} is not a section")
        names = {f.name for f in dataclasses.fields(obj)}
        if part not in names:
            where = ".".join(parts[:i]) or "the top level"
            raise ConfigError(f"{key}: unknown key {part!r} in {where}; valid keys: {sorted(names)}")
        if i == len(parts) - 1:
            hints = typing.get_type_hints(type(obj))
            if is_config(getattr(obj, part)):
                if not isinstance(value, dict):
                    raise ConfigError(f"{key}={value!r}: is a section; set one of its keys instead")
                for sub, v in flatten(value).items():
                    set_dotted(cfg, f"{key}.{sub}", v)
                return
            setattr(obj, part, _coerce(value, hints[part], key))
        else:
            obj = getattr(obj, part)


def yaml_problem(err: yaml.YAMLError) -> str:
    """``"line L, column C: problem"`` of a YAML parser error (1-based, as editors count)."""
    mark = getattr(err, "problem_mark", None) or getattr(err, "context_mark", None)
    problem = getattr(err, "problem", None) or str(err)
    if mark is None:
        return problem
    return f"line {mark.line + 1}, column {mark.column + 1}: {problem}"
