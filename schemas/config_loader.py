"""The one loader of the project's YAML files: recipes, teacher recipes, scenarios, benchmarks and experiments.

Every YAML may name a `base:` YAML (relative to itself) and state only what differs, so a variant says exactly
what it changes; `load_yaml_with_base` merges the chain (mappings key by key, anything else replaced).
`build` turns the merged mapping into a typed dataclass: unknown keys, and values of the wrong type, are refused
with one line naming the file and the key. Each kind of file raises its own error class (a ConfigError, a
ScenarioError, ...), so the CLI's exit codes stay per kind.
"""
from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import yaml

from schemas.errors import DrivekitError


class ConfigError(DrivekitError):
    """A YAML recipe has an unknown key or a bad value."""

    exit_code = 2


def differing_keys(a: dict, b: dict) -> list[str]:
    """The keys, of either mapping, whose values differ between them (a missing key counts as None), sorted."""
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_yaml_with_base(path: str | Path, error: type[DrivekitError] = ConfigError, _seen: tuple = ()) -> dict:
    """The mapping of a YAML file with its `base:` chain merged in (the `base:` key itself removed)."""
    path = Path(path)
    if path.resolve() in _seen:
        raise error(f"{path}: `base:` chain loops back to itself")
    try:
        d = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise error(f"config file {path} does not exist") from None
    except yaml.YAMLError as e:
        raise error(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if d is None or d == {}:
        raise error(f"{path}: the file is empty (no keys); give at least `base:` or one setting")
    if not isinstance(d, dict):
        raise error(f"{path}: a config must be a mapping of keys to values")
    base = d.pop("base", None)
    if base is None:
        return d
    return merge(load_yaml_with_base(path.parent / base, error, _seen + (path.resolve(),)), d)


def build(cls, d: dict, source: str, error: type[DrivekitError] = ConfigError):
    """`cls(**d)`, nested dataclasses built from their sections; unknown keys and mistyped values refused."""
    if not isinstance(d, dict):
        raise error(f"{source}: {cls.__name__} section must be a mapping, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise error(f"{source}: unknown key(s) {', '.join(sorted(unknown))} for {cls.__name__}; "
                    f"known: {', '.join(sorted(names))}")
    kw = {}
    for k, v in d.items():
        t = hints[k]
        if dataclasses.is_dataclass(t):
            kw[k] = build(t, v, f"{source}: {k}", error)
        elif t is tuple and isinstance(v, list):
            kw[k] = tuple(v)
        elif t is float and isinstance(v, (int, str)) and not isinstance(v, bool):
            # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                kw[k] = float(v)
            except ValueError:
                raise error(f"{source}: {k} must be a number, got {v!r}") from None
        elif t in (int, float, bool, str, list, dict) and not isinstance(v, t):
            raise error(f"{source}: {k} must be {t.__name__}, got {v!r}")
        else:
            kw[k] = v
    try:
        return cls(**kw)
    except TypeError as e:
        raise error(f"{source}: {e}") from None
