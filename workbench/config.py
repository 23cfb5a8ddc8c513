"""Scene and study settings: TOML files, ``--set key=value`` overrides, validation helpers.

A settings tree is a nested dict read from TOML. Overrides use dotted keys
(``geometry.s=1.5``); the value is parsed as a TOML value (numbers, booleans, lists, quoted
strings), falling back to a bare string. A dotted key that does not exist in the tree is an
error naming the key and the keys that do exist at that level, so typos never pass silently.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any


class SettingsError(ValueError):
    """A settings value or key is invalid; the message names it and the valid choices."""


def parse_value(text: str) -> Any:
    """Parse one override value as TOML, falling back to a plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """Turn ``["a.b=1", "c=x"]`` into ``{"a.b": 1, "c": "x"}``."""
    result: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SettingsError(f"--set expects key=value, got {item!r}")
        result[key.strip()] = parse_value(value.strip())
    return result


OPEN_TABLES = ("petsc",)
"""Tables whose keys are free (PETSc options: PETSc itself checks them)."""
OPTIONAL_SETTINGS = {
    "model.thickness_points": int,
    "geometry.clamp": str,
    "geometry.tip_cut": str,
    "snap.fold_kick": float,
    "snap.fold_overshoot": float,
    "cycle.retrace": bool,
    "stability.mirror_stride": int,
    "solver.anderson_depth": int,
}
"""Settings with a default that scene files need not list (``--set``, a study's ``[study.set]``,
axes, derived and refined settings may add them), with the type of their values: a key added to
the reference scene would change the hash, and so the folder, of every stored sweep point."""


def apply_overrides(tree: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Return a copy of ``tree`` with dotted-key ``overrides`` applied; unknown keys are errors.

    Inside an :data:`OPEN_TABLES` table (e.g. ``solver.petsc``) a new key is added instead, and
    so is an :data:`OPTIONAL_SETTINGS` key a scene file need not list.
    """
    out = copy.deepcopy(dict(tree))
    for dotted, value in overrides.items():
        node = out
        parts = dotted.split(".")
        for i, part in enumerate(parts):
            leaf_of_open = i == len(parts) - 1 and i > 0 and parts[i - 1] in OPEN_TABLES
            if dotted in OPTIONAL_SETTINGS and i == len(parts) - 1:
                leaf_of_open = True
            if isinstance(node, dict) and part not in node and leaf_of_open:
                node[part] = value
                break
            if not isinstance(node, dict) or part not in node:
                where = ".".join(parts[:i]) or "<top level>"
                known = sorted(node) if isinstance(node, dict) else []
                raise SettingsError(
                    f"unknown setting {dotted!r}: no {part!r} in {where}; known: {known}"
                )
            if i == len(parts) - 1:
                node[part] = value
            else:
                node = node[part]
    return out


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, with the file name in the error on a syntax error."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise SettingsError(f"settings file not found: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{path}: {exc}") from exc


def check_range(
    name: str,
    value: float,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Check that ``value`` is a finite number in the given range, else raise a SettingsError.

    Args:
        name: Parameter name used in the message (e.g. ``"geometry.t"``).
        value: The value to check.
        low: Lower bound, or None.
        high: Upper bound, or None.
        low_open: Exclude the lower bound itself.
        high_open: Exclude the upper bound itself.

    Returns:
        The value as float.
    """
    lo_br, hi_br = ("(" if low_open else "["), (")" if high_open else "]")
    rng = f"{lo_br}{'-inf' if low is None else low}, {'inf' if high is None else high}{hi_br}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SettingsError(f"{name} must be a number in {rng}, got {value!r}")
    v = float(value)
    bad = not math.isfinite(v)
    if low is not None:
        bad |= v <= low if low_open else v < low
    if high is not None:
        bad |= v >= high if high_open else v > high
    if bad:
        raise SettingsError(f"{name} = {value!r} is outside the valid range {rng}")
    return v


def check_bool(name: str, value: Any) -> bool:
    """Check that ``value`` is true or false (not 0/1 or a string), else raise a SettingsError."""
    if not isinstance(value, bool):
        raise SettingsError(f"{name} must be true or false, got {value!r}")
    return value


def check_choice(name: str, value: Any, choices: list[Any] | tuple[Any, ...]) -> Any:
    """Check that ``value`` is one of ``choices``, else raise a SettingsError naming them."""
    if value not in choices:
        raise SettingsError(f"{name} = {value!r} is not one of {list(choices)}")
    return value


def check_keys(name: str, given: Mapping[str, Any], known: list[str] | tuple[str, ...]) -> None:
    """Reject keys of a settings table that the code does not know."""
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise SettingsError(f"unknown key(s) {unknown} in [{name}]; known: {sorted(known)}")


def given_or_default(given: Mapping[str, Any], settings_class: type, key: str) -> Any:
    """The value a settings table gives for ``key``, else the settings dataclass's default.

    Each default is then written once, on the dataclass field (``key`` is the field's name).
    """
    return given[key] if key in given else getattr(settings_class, key)
