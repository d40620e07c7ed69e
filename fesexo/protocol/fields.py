"""The vocabulary protocol fields are declared in: one ``setting`` per field (its key in the file,
type, unit at the edge, allowed range, one-line doc), and the types that convert a file's degrees,
microseconds and milliamperes to SI on load and back when a protocol is written out.

Every field declared this way is checked, converted, described in error messages and in
``fesexo protocol show``, and published in the JSON Schema from this one declaration.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from types import UnionType
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeAlias, Union, cast, get_args, get_origin

from annotated_types import Ge, Gt, Le, Lt, MinLen
from pydantic import AfterValidator, Field, PlainSerializer, Strict, StringConstraints
from pydantic.fields import FieldInfo

from fesexo.units import a_to_ma, deg_to_rad, ma_to_a, rad_to_deg, s_to_us, us_to_s

NUMBER_LIMIT = 1e9  # any magnitude beyond this is a typo, not an experiment


@dataclass(frozen=True)
class EdgeUnit:
    """A unit the file writes a value in, and its conversion to and from SI."""

    name: str
    to_si: Callable[[float], float]
    from_si: Callable[[float], float]


DEG = EdgeUnit("deg", deg_to_rad, rad_to_deg)
US = EdgeUnit("µs", us_to_s, s_to_us)
MA = EdgeUnit("mA", ma_to_a, a_to_ma)
MS = EdgeUnit("ms", lambda x: x / 1e3, lambda x: x * 1e3)
NM_PER_DEG = EdgeUnit("N·m/deg", lambda x: x * 180.0 / math.pi, lambda x: x * math.pi / 180.0)
DEG_S = EdgeUnit("deg/s", deg_to_rad, rad_to_deg)


def _bounded(x: float) -> float:
    if abs(x) > NUMBER_LIMIT:
        raise ValueError("absurd magnitude")
    return float(x)


Number = Annotated[float, Strict(), Field(allow_inf_nan=False), AfterValidator(_bounded)]
Whole = Annotated[int, Strict()]
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict(), StringConstraints(min_length=1, pattern=r"\S")]


def _edge(unit: EdgeUnit) -> Any:
    return Annotated[
        float,
        Strict(),
        Field(allow_inf_nan=False, json_schema_extra={"unit": unit.name}),
        AfterValidator(_bounded),
        AfterValidator(unit.to_si),
        PlainSerializer(unit.from_si, return_type=float),
        unit,
    ]


if TYPE_CHECKING:  # what a loaded value is
    Degrees: TypeAlias = float
    DegreesPerSecond: TypeAlias = float
    Microseconds: TypeAlias = float
    Milliamperes: TypeAlias = float
    Milliseconds: TypeAlias = float
    NewtonMetresPerDegree: TypeAlias = float
else:
    Degrees = _edge(DEG)  # a file's degrees, radians inside
    DegreesPerSecond = _edge(DEG_S)
    Microseconds = _edge(US)
    Milliamperes = _edge(MA)
    Milliseconds = _edge(MS)
    NewtonMetresPerDegree = _edge(NM_PER_DEG)


def _distinct(values: tuple[Any, ...]) -> tuple[Any, ...]:
    if len(set(values)) != len(values):
        raise ValueError("repeats")
    return values


def distinct(item: Any) -> Any:
    """A list of ``item`` without repeats (a TOML array; a tuple inside)."""
    return Annotated[
        tuple[item, ...], AfterValidator(_distinct), Field(json_schema_extra={"uniqueItems": True})
    ]


@dataclass(frozen=True)
class OneOf:
    """The values a text field may take (checked, described and published in the schema)."""

    options: tuple[str, ...]

    def __call__(self, value: str) -> str:
        if value not in self.options:
            raise ValueError("not one of the options")
        return value


def choice(options: tuple[str, ...] | list[str]) -> Any:
    """A text field that must be one of ``options``."""
    one_of = OneOf(tuple(options))
    return Annotated[
        str, Strict(), AfterValidator(one_of), Field(json_schema_extra={"enum": list(options)}), one_of
    ]


def setting(
    doc: str,
    unit: str = "",
    *,
    key: str | None = None,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    min_length: int | None = None,
    default: Any = ...,
    default_factory: Callable[[], Any] | None = None,
    validate_default: bool = False,
) -> Any:
    """Declare one protocol field: ``doc`` says what it is, ``unit`` its SI unit (edge-unit types
    carry their own), ``key`` the file's name for it where it differs from the attribute (a file's
    ``joint_min_deg`` is ``joint_min_rad`` inside), and the allowed range in the file's unit; a
    default with ``validate_default`` is in the file's unit too (converted as a file's value is)."""
    extra: dict[str, Any] = {"json_schema_extra": cast(Any, {"unit": unit})} if unit else {}
    if default_factory is not None:
        return Field(default_factory=default_factory, alias=key, description=doc, **extra)
    return Field(
        default,
        alias=key,
        description=doc,
        ge=ge,
        gt=gt,
        le=le,
        lt=lt,
        min_length=min_length,
        validate_default=validate_default,
        **extra,
    )


# --------------------------------------------------------------------------------------------
# Reading a declaration back: unit and allowed values of a field, in the file's terms
# --------------------------------------------------------------------------------------------


def _metadata(annotation: Any) -> list[Any]:
    return list(get_args(annotation)[1:]) if get_origin(annotation) is Annotated else []


def _required(annotation: Any) -> Any:
    """The type of an optional field when it is given (``X | None`` → ``X``)."""
    args = [a for a in get_args(annotation) if a is not type(None)]
    if get_origin(annotation) in (Union, UnionType) and len(args) == 1:
        return args[0]
    return annotation


def list_item(annotation: Any) -> Any:
    """The item type of a list field (None for any other field)."""
    annotation = _required(annotation)
    base = get_args(annotation)[0] if get_origin(annotation) is Annotated else annotation
    return get_args(base)[0] if get_origin(base) in (tuple, list) else None


def edge_unit(info: FieldInfo) -> EdgeUnit | None:
    """The unit conversion of a field's type (None for a field kept as the file writes it)."""
    annotation = info.annotation
    inner = list_item(annotation) or annotation
    found = [m for m in _metadata(inner) + list(info.metadata) if isinstance(m, EdgeUnit)]
    return found[0] if found else None


def unit_text(info: FieldInfo) -> str:
    """The unit a field is written in, in the file."""
    edge = edge_unit(info)
    if edge is not None:
        return edge.name
    extra = info.json_schema_extra
    return str(extra.get("unit", "")) if isinstance(extra, dict) else ""


def range_text(info: FieldInfo) -> str:
    """'≥ 1 and ≤ 200' from a field's declared bounds (empty without any)."""
    lo: float | None = None
    hi: float | None = None
    lo_open = hi_open = False
    for m in info.metadata:
        if isinstance(m, Ge):
            lo = cast(float, m.ge)
        elif isinstance(m, Gt):
            lo, lo_open = cast(float, m.gt), True
        elif isinstance(m, Le):
            hi = cast(float, m.le)
        elif isinstance(m, Lt):
            hi, hi_open = cast(float, m.lt), True
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '≥'} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '≤'} {hi:g}")
    return " and ".join(parts)


def _kind(annotation: Any, metadata: list[Any]) -> str:
    """What kind of value a type takes: 'a whole number', 'one of "a", "b"', ..."""
    annotation = _required(annotation)
    base = get_args(annotation)[0] if get_origin(annotation) is Annotated else annotation
    one_of = [m for m in _metadata(annotation) + metadata if isinstance(m, OneOf)]
    if one_of:
        return "one of " + ", ".join(f'"{c}"' for c in one_of[0].options)
    if get_origin(base) is Literal:
        return "one of " + ", ".join(f'"{c}"' for c in get_args(base))
    if base is bool:
        return "true or false"
    if base is int:
        return "a whole number"
    if base is float:
        return "a number"
    if base is str:
        return "a non-empty string"
    return "a table ([section])"


def allowed_text(info: FieldInfo, item: bool = False) -> str:
    """What a field accepts (or, with ``item``, each item of a list field), as an error message says
    it: kind, range and unit."""
    annotation, metadata = info.annotation, list(info.metadata)
    unit, bounds = unit_text(info), range_text(info)
    inner = list_item(annotation)
    if inner is not None:
        kind = _kind(inner, [])
        if item:
            return f"{kind} ({unit})" if unit and kind.startswith("a ") else kind
        count = next((m.min_length for m in metadata if isinstance(m, MinLen)), 1)
        what = (
            f"{kind.removeprefix('a ')}s" if kind.startswith("a ") else f"of {kind.removeprefix('one of ')}"
        )
        return f"a list of at least {count} {what}{(' in ' + unit) if unit else ''}, without repeats"
    kind = _kind(annotation, metadata)
    text = kind if not bounds else f"{kind} {bounds}"
    if not unit or kind.startswith(("one of", "true")):
        return text
    return f"{text} {unit}" if " and " in bounds else f"{text} ({unit})"
