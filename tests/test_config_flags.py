"""The flag helper: flags derived from dataclass fields, read back, flat round trips, overrides."""

from __future__ import annotations

import dataclasses

import pytest
from absl import flags

from rmd_tf.config_flags import (
    define_flags, flag_names, from_flags, from_flat_dict, keyed_setting, override, setting, to_flat_dict,
)


@dataclasses.dataclass(frozen=True)
class Inner:
    height: int = setting(256, "Height.", lower_bound=32)
    weights: dict = keyed_setting(lambda: {"a": 0.5, "b": 2.0}, "{}_weight", {"a": "Weight a.", "b": "Weight b."})
    hidden: int = 7  # no help: no flag


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    names: list = setting(default_factory=list, help="Names.")
    ratios: list = setting(default_factory=lambda: [1.0], help="Ratios.", item_type=float)
    mode: str = setting("x", "Mode.", choices=("x", "y"))
    on: bool = setting(True, "Switch.")
    rate: float = setting(1e-4, "Rate.")


def parsed(*argv):
    values = flags.FlagValues()
    define_flags(Outer, values)
    values(["prog", *argv])
    return values


def test_flat_names_help_and_defaults():
    values = parsed()
    assert flag_names(Outer) == ["height", "a_weight", "b_weight", "names", "ratios", "mode", "on", "rate"]
    assert values["a_weight"].help == "Weight a."
    assert from_flags(Outer, values) == Outer()


def test_flags_come_back_typed_and_nested():
    values = parsed("--height=64", "--b_weight=3", "--names=p,q", "--ratios=1,2.5", "--mode=y", "--noon",
                    "--rate=1")
    config = from_flags(Outer, values)
    assert config.inner.height == 64 and config.inner.weights == {"a": 0.5, "b": 3.0}
    assert config.names == ["p", "q"] and config.ratios == [1.0, 2.5]
    assert config.mode == "y" and config.on is False and config.rate == 1.0
    assert config.inner.hidden == 7


def test_bounds_and_choices_are_checked_when_parsed():
    with pytest.raises(flags.IllegalFlagValueError):
        parsed("--height=8")
    with pytest.raises(flags.IllegalFlagValueError):
        parsed("--mode=z")


def test_flat_dict_round_trip_ignores_unknown_keys():
    config = override(Outer(), height=96, a_weight=0.25, names=["m"])
    flat = to_flat_dict(config)
    assert flat["height"] == 96 and flat["a_weight"] == 0.25 and "hidden" not in flat
    assert from_flat_dict(Outer, {**flat, "retired_flag": 1}) == config


def test_override_rejects_unknown_names():
    with pytest.raises(KeyError, match="nonsense"):
        override(Outer(), nonsense=1)


def test_only_and_skip_defined():
    values = flags.FlagValues()
    define_flags(Outer, values, only=["height", "rate"])
    define_flags(Outer, values, only=["height", "on"], skip_defined=True)
    assert {"height", "rate", "on"} <= set(values) and "mode" not in values
    with pytest.raises(KeyError):
        define_flags(Outer, flags.FlagValues(), only=["absent"])


def test_flags_belong_to_the_module_that_defines_them():
    """--helpfull groups flags by module: the caller's, not the helper's."""
    values = parsed()
    assert {flag.name for flag in values.get_flags_for_module(__name__)} >= {"height", "a_weight", "rate"}
    assert not values.get_flags_for_module("rmd_tf.config_flags")


def test_from_flags_reads_only_the_named_flags():
    values = parsed("--height=64", "--rate=2")
    assert from_flags(Outer, values, only=["rate"]) == override(Outer(), rate=2.0)
    with pytest.raises(KeyError, match="absent"):
        from_flags(Outer, values, only=["absent"])


@dataclasses.dataclass(frozen=True)
class Pipeline:
    size: int = setting(8, "Size.")
    views: int | None = None  # internal: the outer `views` flag must not reach it


@dataclasses.dataclass(frozen=True)
class Data:
    views: int = setting(40, "Views.")
    pipeline: Pipeline = Pipeline()


def test_an_internal_field_is_not_set_by_a_flag_of_the_same_name():
    config = override(Data(), views=3, size=16)
    assert config.views == 3 and config.pipeline == Pipeline(size=16, views=None)
    assert from_flat_dict(Data, to_flat_dict(config)) == config


@dataclasses.dataclass(frozen=True)
class Clash:
    views: int = setting(1, "Views.")
    data: Data = Data()


def test_two_settings_with_one_name_are_refused():
    with pytest.raises(ValueError, match="views.*data.views"):
        define_flags(Clash, flags.FlagValues())


def test_notes_extend_a_flags_help_and_name_real_settings():
    values = flags.FlagValues()
    define_flags(Outer, values, only=["rate"], notes={"rate": "Here it is 1."})
    assert values["rate"].help == "Rate. Here it is 1."
    with pytest.raises(KeyError, match="nonsense"):
        define_flags(Outer, flags.FlagValues(), notes={"nonsense": "x"})


@dataclasses.dataclass(frozen=True)
class Ranged:
    rate: float = setting(1e-3, "Rate.", above=0.0)
    beta: float = setting(0.9, "Beta.", lower_bound=0.0, below=1.0)
    size: int = setting(64, "Size.", validator=(lambda value: value % 32 == 0, "a multiple of 32"))
    count: int = setting(3, "Count.", lower_bound=1)


@pytest.mark.parametrize("argv, message", [
    ("--rate=0", "flag --rate=0.0: must be > 0"),
    ("--rate=-1", "flag --rate=-1.0: must be > 0"),
    ("--beta=1", "flag --beta=1.0: must be < 1"),
    ("--beta=-0.5", "flag --beta=-0.5: -0.5 is not"),
    ("--size=48", "flag --size=48: must be a multiple of 32"),
    ("--count=0", "flag --count=0: 0 is not a positive integer"),
])
def test_strict_bounds_and_validators_refuse_nonsense_when_parsed(argv, message):
    values = flags.FlagValues()
    define_flags(Ranged, values)
    with pytest.raises(flags.IllegalFlagValueError, match=message):
        values(["prog", argv])
    fine = flags.FlagValues()
    define_flags(Ranged, fine)
    fine(["prog", "--rate=1e-9", "--beta=0", "--size=96", "--count=1"])
    assert from_flags(Ranged, fine) == Ranged(rate=1e-9, beta=0.0, size=96, count=1)
