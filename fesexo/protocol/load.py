"""Loading a protocol file through its declaration (fesexo.protocol.schema), and turning what the
declaration refuses into one line that names the file, the key, the value and what is allowed."""

from __future__ import annotations

import difflib
import tomllib
from pathlib import Path
from typing import Any, get_args, get_origin

from pydantic import BaseModel, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

from fesexo.errors import ConfigError
from fesexo.protocol.fields import NUMBER_LIMIT, allowed_text, list_item
from fesexo.protocol.schema import (
    FORMAT_1_CONDITIONS,
    Condition,
    Problem,
    ProtocolFile,
    Schedule,
    check_conditions,
)


def read_toml(text: str, path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}", hint="fix the TOML syntax at that line") from exc


def validate_file(raw: dict[str, Any], path: Path, trajectory_text: str | None) -> ProtocolFile:
    """The declaration applied to a parsed TOML document (ConfigError on the first flaw)."""
    try:
        return ProtocolFile.model_validate(raw, context={"file": path, "trajectory_text": trajectory_text})
    except ValidationError as exc:
        raise _config_error(path, exc.errors(), ProtocolFile) from None
    except Problem as problem:
        raise _refused(path, problem.key, problem.value, problem.allowed) from None


def scheduled_conditions(text: str, path: Path) -> tuple[Condition, ...]:
    """The declared conditions a protocol's schedule runs, in declaration order, read without the rest
    of the protocol (the report reads them from session files, whose trajectory file or controller
    packages need not be on this machine)."""
    raw = read_toml(text, path)
    fmt = raw.get("format", 1)
    try:
        declared = TypeAdapter(dict[str, Condition] | None).validate_python(raw.get("conditions"))
        schedule = Schedule.model_validate(raw.get("schedule"))
        check_conditions(declared, fmt if isinstance(fmt, int) else 1, schedule)
    except ValidationError as exc:
        raise ConfigError(f"{path}: its conditions or schedule are not valid ({exc.error_count()} problems)",
                          hint="check the protocol with `fesexo protocol check`") from None  # fmt: skip
    except Problem as problem:
        raise _refused(path, problem.key, problem.value, problem.allowed) from None
    named = (
        {name: c.named(name) for name, c in declared.items()}
        if declared is not None
        else {c.name: c for c in FORMAT_1_CONDITIONS}
    )
    names = (
        schedule.listed if schedule.listed is not None else tuple(n for n, c in named.items() if c.scheduled)
    )
    return tuple(c for c in named.values() if c.name in names)


# --------------------------------------------------------------------------------------------
# Errors in the file's terms
# --------------------------------------------------------------------------------------------


def _show(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _refused(file: Path, key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(
        f"{file}: {key} = {_show(value)} is not allowed: must be {allowed}",
        hint=f"edit {key} in {file.name}, then run `fesexo protocol check {file}`",
    )


def _args(annotation: Any) -> tuple[Any, ...]:
    return get_args(annotation) if get_origin(annotation) is not None else ()


def model_in(annotation: Any) -> type[BaseModel] | None:
    """The section model a field holds (through Annotated, Optional and tables of named entries)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in _args(annotation):
        found = model_in(arg)
        if found is not None:
            return found
    return None


def is_table_of_entries(annotation: Any) -> bool:
    """A field like ``conditions``: a table whose keys are names the file chooses."""
    if get_origin(annotation) is dict:
        return True
    return any(is_table_of_entries(a) for a in _args(annotation) if get_origin(a) is not None or a is dict)


def keys_of(model: type[BaseModel]) -> dict[str, FieldInfo]:
    return {info.alias or name: info for name, info in model.model_fields.items()}


def locate(
    root: type[BaseModel], loc: tuple[int | str, ...]
) -> tuple[type[BaseModel] | None, FieldInfo | None]:
    """The section model a key belongs to, and the key's declaration (None if it has none)."""
    model: type[BaseModel] | None = root
    holder: type[BaseModel] | None = None
    info: FieldInfo | None = None
    entry_name = False
    for part in loc:
        if isinstance(part, int):  # an item of a list: the list's declaration
            continue
        if entry_name:  # the NAME of [conditions.NAME]
            entry_name = False
            continue
        if model is None:
            return holder, None
        fields = keys_of(model)
        if part not in fields:
            return model, None
        holder, info = model, fields[part]
        model = model_in(info.annotation)
        entry_name = is_table_of_entries(info.annotation)
    return holder, info


def section_model(root: type[BaseModel], loc: tuple[int | str, ...]) -> type[BaseModel] | None:
    """The section model of the table at ``loc``."""
    if not loc:
        return root
    _, info = locate(root, loc)
    return model_in(info.annotation) if info is not None else None


def _dotted(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _config_error(file: Path, errors: list[ErrorDetails], root: type[BaseModel]) -> ConfigError:
    """One line for the first problem pydantic found, in the file's terms."""
    missing = [e for e in errors if e["type"] == "missing"]
    strays = [e for e in errors if e["type"] == "extra_forbidden"]
    for e in missing:  # a key missing beside one the declaration does not know: most likely misspelt
        parent, key = e["loc"][:-1], str(e["loc"][-1])
        near = [str(s["loc"][-1]) for s in strays if s["loc"][:-1] == parent]
        close = difflib.get_close_matches(key, near, n=1, cutoff=0.6)
        if close:
            return ConfigError(
                f"{file}: missing key {_dotted(e['loc'])}; {_dotted((*parent, close[0]))} is not a key "
                f"(did you mean {key}?)",
                hint=f"rename {close[0]} to {key} in {file.name}",
            )
    first = errors[0]
    loc = tuple(first["loc"])
    key = _dotted(loc)
    if first["type"] == "missing":
        return ConfigError(
            f"{file}: missing key {key}",
            hint=f"add {key} to {file.name} (see `fesexo protocol show` for every key)",
        )
    _holder, info = locate(root, loc)
    if first["type"] == "extra_forbidden":
        section = section_model(root, loc[:-1])
        known = sorted(keys_of(section)) if section is not None else []
        close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.6)
        guess = f" (did you mean {close[0]}?)" if close else ""
        return ConfigError(
            f"{file}: unknown key {key}{guess}; known keys here: {', '.join(known)}",
            hint=f"remove or correct {key} in {file.name}",
        )
    if info is None:
        return _refused(file, key, first.get("input"), first["msg"].lower())
    if first["type"] in ("model_type", "dict_type") and model_in(info.annotation) is not None:
        return _refused(file, key, first.get("input"), "a table ([section])")
    allowed = allowed_text(info, item=isinstance(loc[-1], int) and list_item(info.annotation) is not None)
    if first["type"] == "finite_number":
        allowed = allowed.replace("a number", "a finite number", 1)
    elif "absurd magnitude" in first["msg"]:
        allowed += f" (at most {NUMBER_LIMIT:g} in magnitude)"
    return _refused(file, key, first.get("input"), allowed)
