"""What the deploy configs share: field checks with clear messages, and loading from TOML."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, TypeVar

Config = TypeVar("Config")


def check_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} is out of range: a finite number > 0 is allowed")


def check_non_negative(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}={value!r} is out of range: a finite number >= 0 is allowed")


def check_int(name: str, value: Any, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name}={value!r} is out of range: an integer in {lo}..{hi} is allowed")


def check_vector(name: str, value: Any) -> tuple[float, float, float]:
    """Three finite numbers, or a ValueError naming the field."""
    if not isinstance(value, tuple | list) or len(value) != 3:
        raise ValueError(f"{name}={value!r} is malformed: three numbers (north, east, down) are allowed")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{name}={value!r} is malformed: three finite numbers are allowed")
    return float(value[0]), float(value[1]), float(value[2])


def config_from_toml(cls: type[Config], path: str | Path, **overrides: Any) -> Config:
    """A frozen config dataclass from a TOML file of its fields, with overrides; unknown names raise ValueError."""
    data = tomllib.loads(Path(path).read_text())
    data.update(overrides)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown} in {path}: allowed are {sorted(known)}")
    # TOML gives lists; the frozen configs hold tuples.
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
