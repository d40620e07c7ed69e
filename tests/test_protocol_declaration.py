"""One declaration per protocol field drives loading, messages, `fesexo protocol show`, the JSON Schema
editors use, and `derive`: every declared bound is enforced by the loader and published in the
schema, and the two agree on every value."""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import tomlkit
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.errors import ConfigError
from fesexo.protocol import ProtocolFile, builtin_protocols_dir, load_protocol, parse_protocol
from fesexo.protocol.describe import json_schema, setting_rows
from fesexo.protocol.fields import range_text
from fesexo.protocol.files import SCHEMA_NAME
from fesexo.protocol.load import locate
from tests.conftest import write_protocol

runner = CliRunner()
SCHEMA = json.loads(json_schema())


def _leaves(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict) and value and key != "params":
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _schema_accepts(document: dict[str, Any]) -> bool:
    try:
        jsonschema.validate(document, SCHEMA)
    except jsonschema.ValidationError:
        return False
    return True


def _bounded_fields() -> list[tuple[str, float, str]]:
    """(dotted key, a value just outside one of its declared bounds, which bound) for every numeric
    field of the default protocol that declares a bound."""
    out = []
    for row in setting_rows(load_protocol()):
        if not isinstance(row.value, int | float) or isinstance(row.value, bool):
            continue
        _, info = locate(ProtocolFile, tuple(row.key.split(".")))
        assert info is not None, row.key
        integer = isinstance(row.value, int)
        for m in info.metadata:
            for name, below in (("ge", True), ("gt", True), ("le", False), ("lt", False)):
                bound = getattr(m, name, None) if type(m).__name__.lower() == name else None
                if bound is None:
                    continue
                step = 1 if integer else max(abs(bound) * 1e-6, 1e-9)
                exclusive = name in ("gt", "lt")
                outside = bound if exclusive else (bound - step if below else bound + step)
                out.append((row.key, int(outside) if integer else float(outside), f"{name} {bound}"))
    return out


def test_every_field_is_declared_with_a_doc_and_the_shipped_schema_is_current() -> None:
    rows = setting_rows(load_protocol())
    assert all(row.doc for row in rows), [row.key for row in rows if not row.doc]
    shipped = (builtin_protocols_dir() / SCHEMA_NAME).read_text(encoding="utf-8")
    assert shipped == json_schema(), "run: fesexo protocol schema > protocols/fesexo-protocol.schema.json"
    result = runner.invoke(app, ["protocol", "schema"])
    assert result.exit_code == 0 and json.loads(result.stdout) == SCHEMA


def test_protocol_show_lists_every_key_of_the_file_with_its_unit(default_text: str) -> None:
    shown = {row.key: row for row in setting_rows(load_protocol())}
    for key in _leaves(tomllib.loads(default_text)):
        assert key in shown, f"{key} is in the default protocol but not in `fesexo protocol show`"
    assert shown["safety.joint_min_deg"].unit == "deg" and shown[
        "safety.joint_min_deg"
    ].value == pytest.approx(-73.6)
    assert shown["control.mpc.solver"].allowed.startswith('one of "daqp"')
    assert shown["schedule.conditions"].value is None  # optional, left out: every condition runs
    result = runner.invoke(app, ["protocol", "show"], env={"COLUMNS": "250"})
    assert result.exit_code == 0 and "pulse_width_max_us" in result.output and "µs" in result.output


def test_the_default_protocol_satisfies_its_schema(default_text: str) -> None:
    assert _schema_accepts(tomllib.loads(default_text))


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("horizon = 25", "horizon = 0", "control.mpc.horizon"),
        ('solver = "daqp"', 'solver = "magic"', "control.mpc.solver"),
        ("kd = 1.75", "kd = 1.75\nki = 1.0", "control.pd.ki"),
        ("fes = false", 'fes = "no"', "conditions.pd.fes"),
        ("angle_count = 8", "angle_count = 8.5", "calibration.torque_map.angle_count"),
        (
            'muscles = ["biceps", "triceps"]',
            'muscles = ["biceps", "biceps"]',
            "calibration.recruitment.muscles",
        ),
    ],
)
def test_the_schema_and_the_loader_refuse_the_same_values(
    old: str, new: str, key: str, default_text: str, tmp_path: Path
) -> None:
    text = default_text.replace(old, new, 1)
    assert not _schema_accepts(tomllib.loads(text))
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_protocol(text, tmp_path / "study.toml")


def test_every_declared_bound_is_enforced_by_the_loader_and_the_schema(
    default_text: str, tmp_path: Path
) -> None:
    """Each numeric field set just outside each of its bounds: refused by both, naming the key."""
    cases = _bounded_fields()
    assert len(cases) > 80  # the declaration bounds almost every number
    for key, outside, bound in cases:
        doc = tomlkit.parse(default_text)
        *tables, name = key.split(".")
        table: Any = doc
        for t in tables:
            table = table[t]
        if isinstance(table[name], list):
            continue
        table[name] = outside
        text = tomlkit.dumps(doc)
        assert not _schema_accepts(tomllib.loads(text)), (
            f"the schema accepts {key} = {outside} (bound {bound})"
        )
        with pytest.raises(ConfigError) as info:
            parse_protocol(text, tmp_path / "study.toml")
        assert key in info.value.message, (key, outside, info.value.message)


def test_range_text_is_what_messages_say(tmp_path: Path, default_text: str) -> None:
    info = ProtocolFile.model_fields["safety"].annotation.model_fields["exo_torque_max_nm"]  # type: ignore[union-attr]
    assert range_text(info) == "> 0 and ≤ 100"
    with pytest.raises(
        ConfigError,
        match=r"safety\.exo_torque_max_nm = 0\.0 is not allowed: must be a number > 0 and ≤ 100 N·m",
    ):
        parse_protocol(
            default_text.replace("exo_torque_max_nm = 8.0", "exo_torque_max_nm = 0.0"), tmp_path / "x.toml"
        )


def test_derive_adds_a_declared_key_the_file_leaves_out_and_names_the_closest_for_others(
    tmp_path: Path,
) -> None:
    protocol = load_protocol()
    subset = protocol.derive({"schedule.conditions": ["pd", "mpc"]})
    assert subset.schedule.conditions == ("pd", "mpc") and subset.schedule.trial_count == 10
    assert "# every declared condition is scheduled" in subset.text  # the file's comments are kept
    assert subset.sha256 != protocol.sha256
    with pytest.raises(ConfigError, match=r"no key schedule\.repetition \(did you mean repetitions\?\)"):
        protocol.derive({"schedule.repetition": 2})
    with pytest.raises(ConfigError, match=r"schedule\.conditions\[1\]"):
        protocol.derive({"schedule.conditions": ["pd", "mpcc"]})


def test_a_format_1_protocol_runs_the_papers_four_conditions(default_text: str, tmp_path: Path) -> None:
    doc = tomlkit.parse(default_text)
    doc["format"] = 1
    del doc["conditions"]
    protocol = load_protocol(write_protocol(tmp_path, tomlkit.dumps(doc)))
    assert [(c.name, c.controller, c.fes) for c in protocol.conditions.values()] == [
        ("pd", "pd", False), ("pd-fes", "pd", True), ("mpc", "mpc", False), ("mpc-fes", "mpc", True)
    ]  # fmt: skip
    doc["format"] = 2
    with pytest.raises(ConfigError, match="conditions"):
        parse_protocol(tomlkit.dumps(doc), tmp_path / "x.toml")


def test_values_reach_the_code_in_si(protocol: Any) -> None:
    assert protocol.safety.joint_min_rad == pytest.approx(math.radians(-73.6))
    assert protocol.safety.pulse_width_max_s == pytest.approx(500e-6)
    assert protocol.safety.current_max_a == pytest.approx(0.070)
    assert protocol.safety.deadline_miss_threshold_s == pytest.approx(1e-3)
    assert protocol.safety.soft_limit_stiffness_nm_per_rad == pytest.approx(0.5 * 180 / math.pi)
    assert protocol.control.mpc.error_threshold_rad == pytest.approx(math.radians(1.0))


KEYS = [row.key for row in setting_rows(load_protocol())]
ANY_TOML_VALUE = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), max_size=4),
    st.lists(st.text(max_size=6), max_size=3),
    st.dictionaries(st.text(min_size=1, max_size=6), st.integers(), max_size=2),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS), value=ANY_TOML_VALUE)
def test_any_value_at_any_key_loads_or_is_refused_in_one_line_naming_it(
    key: str, value: Any, default_text: str, tmp_path: Path
) -> None:
    doc = tomlkit.parse(default_text)
    *tables, name = key.split(".")
    table: Any = doc
    for t in tables:
        table = table[t]
    table[name] = value
    try:
        protocol = parse_protocol(tomlkit.dumps(doc), tmp_path / "study.toml")
    except ConfigError as exc:
        assert "\n" not in exc.message
        named = re.match(
            r".*?study\.toml: (?:missing key |unknown key )?([^\s;(]+?)(?:\[\d+\])?(?: =|;|$| \()",
            exc.message,
        )
        assert named is not None, exc.message
        # the key mutated, a key inside it, or another declared key a cross-check relates it to
        assert named.group(1).startswith(key) or named.group(1) in KEYS or key.startswith(named.group(1)), (
            exc.message
        )
        return
    assert protocol.sha256  # it loaded: a valid protocol
