"""Parameters described once: a dataclass field carries its default, description and allowed values.

`param(...)` makes the field; `ParamSpec` is what the node declares, what `config/place_node.yaml`, the table in
docs/node.md and the CLI help are generated from, and what `check_fields` validates against.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from spherevlad_ros.errors import ConfigError

_KEY = "spherevlad_param"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: dotted name, default, what it does and its allowed values (inclusive range or choices)."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    pipeline: bool = False
    """True: a PipelineConfig key (the node passes it to PipelineConfig.from_dict under the same name)."""

    @property
    def type_name(self) -> str:
        return type(self.default).__name__

    @property
    def constraints(self) -> str:
        """Human-readable allowed values (ParameterDescriptor.additional_constraints)."""
        if self.choices:
            return "one of: " + ", ".join(repr(c) for c in self.choices)
        if self.low is not None and self.high is not None:
            return f"range {_num(self.low)} .. {_num(self.high)}"
        return ""

    def problem(self, value: Any) -> str | None:
        """Why `value` is not allowed, or None."""
        if self.choices is not None and value not in self.choices:
            return f"parameter {self.name!r} = {value!r} is not {self.constraints}"
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None
        if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
            return f"parameter {self.name!r} = {value!r} is outside {self.constraints}"
        return None


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e12 else f"{x:g}"


def param(
    default: Any,
    description: str,
    low: float | None = None,
    high: float | None = None,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field with its documentation: `x: float = param(1.0, "what x does", 0.0, 10.0)`."""
    meta = {_KEY: (description, low, high, choices)}
    return dataclasses.field(default=default, metadata=meta)


def field_specs(instance: Any, prefix: str, *, pipeline: bool = False) -> list[ParamSpec]:
    """ParamSpecs of the `param` fields of a dataclass instance, named `prefix.field`, defaults from the instance."""
    specs = []
    for f in dataclasses.fields(instance):
        if _KEY not in f.metadata:
            raise TypeError(f"{type(instance).__name__}.{f.name} is not declared with param(...)")
        description, low, high, choices = f.metadata[_KEY]
        value = getattr(instance, f.name)
        if isinstance(value, bool | str):
            low = high = None
        specs.append(ParamSpec(f"{prefix}.{f.name}", value, description, low, high, choices, pipeline))
    return specs


def check_fields(instance: Any, prefix: str) -> None:
    """Raise ConfigError naming the first field of `instance` outside its declared range or choices."""
    for spec in field_specs(instance, prefix):
        problem = spec.problem(spec.default)
        if problem:
            raise ConfigError(problem)
