"""Settings written once: dataclass fields carry their help, and absl flags are derived from them.

A config is a (possibly nested) dataclass. Each leaf field becomes one flat flag of the same
name; a nested dataclass field contributes its own fields under their own names, so flag
names stay flat (`--height`, not `--data.height`) and flag files keep working:

    @dataclasses.dataclass(frozen=True)
    class PipelineConfig:
        height: int = setting(256, "Training image height (multiple of 32).")

    define_flags(TrainConfig)              # one flag per leaf, default and help from the field
    config = from_flags(TrainConfig)       # the nested config back from the parsed flags
    flat = to_flat_dict(config)            # {"height": 256, ...}: the run's flags.json
    config = from_flat_dict(TrainConfig, flat)
    config = override(config, height=96)  # flat names into the nested config (the demo)

Field metadata understood here (set with `setting`):
    help:      the flag's help text; a field without help gets no flag (internal settings).
    choices:   an enum flag.
    item_type: the type of a list flag's items (default str).
    lower_bound / upper_bound: inclusive bounds of a numeric flag, checked when the flags are parsed.
    above / below: strict bounds (a learning rate > 0, a beta < 1), checked when parsed.
    validator: (predicate, message): any other check of the parsed value (a multiple of 32).
    keyed:     a dict field of floats that becomes one flag per key: `keyed` is the flag-name
               pattern ("{}_weight") and `key_help` maps each key to its help.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from absl import flags

# The flags defined here belong to the module that calls `define_flags` (its --helpfull group).
flags.disclaim_key_flags()

_MISSING = dataclasses.MISSING


def setting(
    default: Any = _MISSING,
    help: str | None = None,  # noqa: A002  (the absl word)
    *,
    default_factory: Callable[[], Any] | None = None,
    choices: typing.Sequence[str] | None = None,
    item_type: type | None = None,
    lower_bound: float | None = None,
    upper_bound: float | None = None,
    above: float | None = None,
    below: float | None = None,
    validator: tuple[Callable[[Any], bool], str] | None = None,
) -> Any:
    """A dataclass field whose metadata makes it a flag (see the module docstring)."""
    metadata = {"help": help, "choices": tuple(choices) if choices else None, "item_type": item_type,
                "lower_bound": lower_bound, "upper_bound": upper_bound, "above": above, "below": below,
                "validator": validator}
    if default_factory is not None:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def keyed_setting(
    default_factory: Callable[[], dict], pattern: str, key_help: Mapping[str, str],
    lower_bound: float | None = None,
) -> Any:
    """A dict-of-floats field with one flag per key, named `pattern.format(key)`, each >= `lower_bound`."""
    return dataclasses.field(default_factory=default_factory,
                             metadata={"keyed": pattern, "key_help": dict(key_help), "lower_bound": lower_bound})


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One flag: its flat name, where it sits in the config, its field and default."""

    name: str
    path: tuple[str, ...]  # attribute path in the nested config
    key: str | None  # for keyed (dict) fields: the dict key
    field: dataclasses.Field
    default: Any


def _is_config(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def _defaults(config_class: type) -> Any:
    return config_class()


def leaves(config: Any, prefix: tuple[str, ...] = ()) -> Iterator[Leaf]:
    """Every flag of `config` (a dataclass instance or class with defaults for every field)."""
    if isinstance(config, type):
        config = _defaults(config)
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        path = (*prefix, field.name)
        if _is_config(value):
            yield from leaves(value, path)
        elif "keyed" in field.metadata:
            for key, item in value.items():
                yield Leaf(field.metadata["keyed"].format(key), path, key, field, item)
        elif field.metadata.get("help"):
            yield Leaf(field.name, path, None, field, value)


def flag_names(config: Any) -> list[str]:
    """The flat flag names of a config class or instance."""
    return list(_leaves_by_name(config))


def _leaves_by_name(config: Any, prefix: tuple[str, ...] = ()) -> dict[str, Leaf]:
    """{flat name: leaf}; two leaves with one name would be one flag for two settings."""
    by_name = {}
    for leaf in leaves(config, prefix):
        if leaf.name in by_name:
            raise ValueError(f"{type(config).__name__}: two settings are named {leaf.name!r} "
                             f"({'.'.join(by_name[leaf.name].path)} and {'.'.join(leaf.path)})")
        by_name[leaf.name] = leaf
    return by_name


def _help(leaf: Leaf) -> str:
    if leaf.key is not None:
        return leaf.field.metadata["key_help"][leaf.key]
    return leaf.field.metadata["help"]


def define_flags(
    config: Any,
    flag_values: flags.FlagValues = flags.FLAGS,
    only: typing.Iterable[str] | None = None,
    skip_defined: bool = False,
    notes: Mapping[str, str] | None = None,
) -> None:
    """Defines one absl flag per leaf of `config` (a class: its defaults; an instance: its values).

    Args:
        config: the dataclass (or an instance, whose values become the defaults).
        flag_values: where to define them.
        only: define just these flat names (a tool that uses part of a config).
        skip_defined: leave flags that already exist alone (several apps sharing one group).
        notes: flat name -> a sentence appended to that flag's help (why a tool's default
            differs from the field's, say).
    """
    by_name = _leaves_by_name(config)
    names = list(by_name) if only is None else _known(config, only)
    notes = dict(notes or {})
    _known(config, notes)
    for name in names:
        if not (skip_defined and name in flag_values):
            _define(by_name[name], flag_values, notes.get(name))


def _known(config: Any, names: typing.Iterable[str]) -> list[str]:
    """`names`, checked to be flat names of `config` (KeyError naming the others)."""
    names = list(names)
    unknown = set(names) - set(flag_names(config))
    if unknown:
        raise KeyError(f"{sorted(unknown)} are not settings of {type(config).__name__}")
    return names


def _define(
    leaf: Leaf, flag_values: flags.FlagValues, note: str | None = None
) -> None:
    metadata, default, text = leaf.field.metadata, leaf.default, _help(leaf)
    if note:
        text = f"{text} {note}"
    bounds = {key: metadata.get(key) for key in ("lower_bound", "upper_bound") if metadata.get(key) is not None}
    if metadata.get("choices"):
        flags.DEFINE_enum(leaf.name, default, list(metadata["choices"]), text, flag_values=flag_values)
    elif isinstance(default, bool):
        flags.DEFINE_bool(leaf.name, default, text, flag_values=flag_values)
    elif isinstance(default, int):
        flags.DEFINE_integer(leaf.name, default, text, flag_values=flag_values, **bounds)
    elif isinstance(default, float):
        flags.DEFINE_float(leaf.name, default, text, flag_values=flag_values, **bounds)
    elif isinstance(default, (list, tuple)):
        flags.DEFINE_list(leaf.name, [str(v) for v in default], text, flag_values=flag_values)
    else:
        flags.DEFINE_string(leaf.name, default, text, flag_values=flag_values)
    for predicate, message in _validators(metadata):
        flags.register_validator(leaf.name, predicate, f"must be {message}", flag_values=flag_values)


def _validators(metadata: Mapping[str, Any]) -> list[tuple[Callable[[Any], bool], str]]:
    """The strict bounds and the free check of a field, as (predicate, what the value must be)."""
    checks = []
    if metadata.get("above") is not None:
        above = metadata["above"]
        checks.append((lambda value: value > above, f"> {above:g}"))
    if metadata.get("below") is not None:
        below = metadata["below"]
        checks.append((lambda value: value < below, f"< {below:g}"))
    if metadata.get("validator") is not None:
        checks.append(metadata["validator"])
    return checks


def _converted(leaf: Leaf, value: Any) -> Any:
    """A flag or JSON value in the field's own type (list items, tuples, floats given as ints)."""
    default = leaf.default
    if isinstance(default, (list, tuple)):
        item_type = leaf.field.metadata.get("item_type") or str
        items = [item_type(v) for v in (value or [])]
        return tuple(items) if isinstance(default, tuple) else items
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _build(config: Any, values: Mapping[str, Any], prefix: tuple[str, ...] = ()) -> Any:
    """A copy of `config` with the leaves named in `values` (flat names) replaced."""
    changes = {}
    by_name = _leaves_by_name(config, prefix)
    for field in dataclasses.fields(config):
        current = getattr(config, field.name)
        path = (*prefix, field.name)
        if _is_config(current):
            nested = _build(current, values, path)
            if nested is not current:
                changes[field.name] = nested
        elif "keyed" in field.metadata:
            updated = dict(current)
            for key in current:
                name = field.metadata["keyed"].format(key)
                if name in values:
                    updated[key] = _converted(by_name[name], values[name])
            if updated != current:
                changes[field.name] = updated
        elif field.name in values and field.name in by_name and by_name[field.name].path == path:
            changes[field.name] = _converted(by_name[field.name], values[field.name])
    return dataclasses.replace(config, **changes) if changes else config


def from_flags(
    config: Any, flag_values: flags.FlagValues = flags.FLAGS, only: typing.Iterable[str] | None = None
) -> Any:
    """The config with the values of its parsed flags.

    Args:
        config: a class (its defaults), or an instance to start from.
        flag_values: the parsed flags; settings without a defined flag keep their value.
        only: read just these flat names (the flags a tool defined with `define_flags(only=)`).
    """
    if isinstance(config, type):
        config = _defaults(config)
    names = flag_names(config) if only is None else _known(config, only)
    values = {name: flag_values[name].value for name in names if name in flag_values}
    return _build(config, values)


def override(config: Any, **values: Any) -> Any:
    """A copy of `config` with flat-named settings replaced; unknown names raise KeyError."""
    _known(config, values)
    return _build(config, values)


def to_flat_dict(config: Any) -> dict[str, Any]:
    """{flat name: value} of every leaf (lists for tuples), JSON-ready."""
    flat = {}
    for leaf in leaves(config):
        flat[leaf.name] = list(leaf.default) if isinstance(leaf.default, (list, tuple)) else leaf.default
    return flat


def from_flat_dict(config: Any, values: Mapping[str, Any]) -> Any:
    """The config (class or instance) with the known flat names of `values`; others are ignored."""
    if isinstance(config, type):
        config = _defaults(config)
    known = set(flag_names(config))
    return _build(config, {key: value for key, value in values.items() if key in known})
