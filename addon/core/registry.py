"""One name -> class registry per concept, shared by the UI enums, the CLI flags and the core.

A registered class describes itself (``name``, ``label``, ``description`` and its tunable
``parameters``) so that the Blender panel and ``argparse`` are generated from the same table the
core uses, and a new variant needs one class, not three edits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Type, TypeVar


@dataclass(frozen=True)
class Parameter:
    """One tunable keyword of a registered variant (a filter's B, a pattern's m, ...)."""

    name: str  # the keyword accepted by make()/generate()
    default: float
    minimum: float
    maximum: float
    description: str  # one sentence, shown as the UI tooltip and the CLI help
    kind: type = float  # float or int

    def validate(self, value: Any, owner: str) -> float:
        """Return ``value`` converted to ``kind`` or raise ValueError naming it and the limits."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{owner}: {self.name}={value!r} is not a number")
        if self.kind is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(f"{owner}: {self.name}={value!r} is not an integer")
            value = int(value)
        else:
            value = float(value)
        if not math.isfinite(value) or not (self.minimum <= value <= self.maximum):
            raise ValueError(
                f"{owner}: {self.name}={value!r} is outside [{self.minimum}, {self.maximum}]"
            )
        return value


def validate_params(owner: str, parameters: tuple, given: Mapping[str, Any]) -> Dict[str, Any]:
    """Fill defaults and validate keywords against a variant's ``parameters`` tuple."""
    known = {p.name: p for p in parameters}
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ValueError(
            f"{owner}: unknown parameter(s) {unknown}; valid ones are {sorted(known)}"
        )
    return {
        name: (p.validate(given[name], owner) if name in given else p.default)
        for name, p in known.items()
    }


T = TypeVar("T")


def lookup(registry: Mapping[str, Type[T]], name: Any, what: str) -> Type[T]:
    """``registry[name]`` or a ValueError that names the bad value and the valid ones."""
    if not isinstance(name, str) or name not in registry:
        raise ValueError(f"{name!r} is not a {what}; choose one of {sorted(registry)}")
    return registry[name]
