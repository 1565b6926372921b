"""Strict checks of decoded JSON values for the manifest reader (`rmd_tf.data.manifest`): an
object's required and unknown fields, a value's JSON type, a square array of numbers.

`plain_fields` decides in one quick pass whether a whole record is of the common, valid form (every
field there and of exactly its type); only records that are not go through the field-by-field
checks, which name what is wrong. A manifest at the paper's scale has about 250k records.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from rmd_tf.errors import FormatError


def plain_fields(item: object, types: dict[str, type | int], required: frozenset[str]) -> dict | None:
    """The record's field values as the field-by-field parser gives them (numbers of a `float`
    field as floats), when `item` is an object with every `required` field, no field outside
    `types` and each value of exactly its JSON type (`types`: str, int, float for a number, list
    for an array of integers, or the size of a square matrix of numbers); None otherwise."""
    if type(item) is not dict or not (item.keys() >= required and item.keys() <= types.keys()):
        return None
    for name, value in item.items():
        kind = types[name]
        if kind is float:
            plain = type(value) in (int, float)
        elif kind is list:
            plain = type(value) is list and set(map(type, value)) <= {int}
        elif type(kind) is int:
            plain = _is_matrix(value, kind)
        else:
            plain = type(value) is kind
        if not plain:
            return None
    return {name: float(value) if types[name] is float else value for name, value in item.items()}


def record_object(item: object, required: Sequence[str], optional: Sequence[str], where: str) -> tuple[dict, str]:
    """A record's JSON object with its fields checked, and `where` naming its scene when readable."""
    item = expect(item, dict, "an object", where)
    if isinstance(item.get("scene"), str):
        where += f" (scene {item['scene']!r})"
    check_fields(item, required, optional, where)
    return item, where


def check_fields(item: dict, required: Sequence[str], optional: Sequence[str], where: str) -> None:
    missing = [name for name in required if name not in item]
    if missing:
        raise FormatError(f"{where}: missing field(s) {', '.join(missing)}")
    unknown = sorted(set(item) - set(required) - set(optional))
    if unknown:
        raise FormatError(f"{where}: unknown field(s) {', '.join(unknown)}")


def expect(value: object, kind: type | tuple, description: str, where: str):
    # bool is an int in Python but never a valid number here.
    if isinstance(value, bool) or not isinstance(value, kind):
        raise FormatError(f"{where}: expected {description}, got {json_type(value)}")
    return value


def matrix(value: object, size: int, where: str) -> np.ndarray:
    if not _is_matrix(value, size):
        raise FormatError(f"{where}: expected a {size}x{size} array of numbers")
    return np.array(value, dtype=np.float64)


def json_type(value: object) -> str:
    names = {type(None): "null", bool: "a boolean", int: "a number", float: "a number",
             str: "a string", list: "an array", dict: "an object"}
    return names.get(type(value), type(value).__name__)


def _is_matrix(value: object, size: int) -> bool:
    """Whether `value` is a size x size JSON array (a list of lists) of numbers."""
    if not (isinstance(value, list) and len(value) == size
            and all(isinstance(row, list) and len(row) == size for row in value)):
        return False
    entries = list(itertools.chain.from_iterable(value))
    return set(map(type, entries)) <= {int, float} or all(_is_json_number(x) for x in entries)


def _is_json_number(value: object) -> bool:
    # bool is an int in Python but never a valid number here.
    return isinstance(value, (int, float)) and not isinstance(value, bool)
