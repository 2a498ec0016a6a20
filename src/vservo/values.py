"""Checks of single values outside problem files: controller parameters (and the sweep grid's values).

The same pydantic machinery as the problem model (:mod:`vservo.schema`): a value of the default's
type (an int is taken for a float), finite, within [minimum, maximum], or one of the choices.
"""

from __future__ import annotations

from functools import cache
from typing import Annotated, Any, Literal

from pydantic import Field, Strict, TypeAdapter, ValidationError


def value_expectation(default: Any, choices: tuple | None = None, minimum: float | None = None,
                      maximum: float | None = None) -> str:
    """A value like ``default`` (same type) within the bounds, in words: "float (finite, >= 0.0)"."""
    if choices is not None:
        return "one of " + ", ".join(map(str, choices))
    kind = type(default)
    extra = ["finite"] if kind is float else []
    extra += [f">= {minimum}"] if minimum is not None else []
    extra += [f"<= {maximum}"] if maximum is not None else []
    return kind.__name__ + (f" ({', '.join(extra)})" if extra else "")


@cache
def value_adapter(kind: type, choices: tuple | None = None, minimum: float | None = None,
                  maximum: float | None = None) -> TypeAdapter[Any]:
    """The validator of a value of type ``kind``: finite, in range, or one of ``choices``."""
    if choices is not None:
        return TypeAdapter(Literal[choices])  # type: ignore[arg-type]
    if kind is type(None):
        return TypeAdapter(Any)
    bounds = Field(ge=minimum, le=maximum, allow_inf_nan=False if kind is float else None)
    tp: Any = Annotated[kind, Strict(), bounds]
    return TypeAdapter(tp)


def check_param(default: Any, value: Any, choices: tuple | None = None, minimum: float | None = None,
                maximum: float | None = None) -> Any:
    """Validated ``value`` (ints become floats where ``default`` is a float); ValueError says what was expected."""
    try:
        kind: Any = type(default)
        return value_adapter(kind, choices, minimum, maximum).validate_python(value)
    except ValidationError:
        raise ValueError(f"expected {value_expectation(default, choices, minimum, maximum)}, got {value!r}") from None
