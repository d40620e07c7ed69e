"""A protocol as run: its validated settings, its text and the trajectory it pinned, its hash, and
the ways to change it that keep all three in step (``derive``, ``save``)."""

from __future__ import annotations

import difflib
import hashlib
import json
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import tomlkit

from fesexo.errors import ConfigError
from fesexo.protocol.files import default_protocol_path
from fesexo.protocol.load import keys_of, read_toml, section_model, validate_file
from fesexo.protocol.schema import (
    Calibration,
    Condition,
    Control,
    ProtocolFile,
    Rig,
    Safety,
    Schedule,
    Stimulation,
    TrajectorySettings,
)

# The settings only trials read: a calibration (the workflow's and its procedures') reads none of them,
# so protocols that differ only here calibrate a subject alike (tests/workflow/test_shared_calibration.py
# holds two such calibrations of a virtual subject equal, number for number).
TRIAL_ONLY_SETTINGS: dict[str, Any] = {
    "study": True,
    "conditions": True,
    "schedule": True,
    "trajectory": True,
    "control": {"model", "pd", "pd_fes", "mpc", "mpc_latency", "allocation"},
}


@dataclass(frozen=True)
class Protocol:
    """A validated study protocol; ``text`` is the file as run, ``sha256`` identifies it together with
    the trajectory it runs (``trajectory.csv_text``): what a session records as what it ran.

    Change a protocol with ``derive`` (text and hash recomputed); a protocol changed otherwise (e.g.
    ``dataclasses.replace``) no longer matches its text, and ``check_identity`` refuses it.
    """

    path: Path
    text: str
    sha256: str
    settings: ProtocolFile

    @property
    def name(self) -> str:
        return self.settings.study.name

    @cached_property
    def calibration_sha256(self) -> str:
        """What identifies the calibration this protocol runs: every validated setting but the trials'
        own (TRIAL_ONLY_SETTINGS). Protocols with the same calibrate a subject the same way, so on the
        simulated rig one calibration serves them all (a sweep over controller settings)."""
        settings = self.settings.model_dump(mode="json", exclude=TRIAL_ONLY_SETTINGS)
        return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()

    @property
    def description(self) -> str:
        return self.settings.study.description

    @property
    def calibration(self) -> Calibration:
        return self.settings.calibration

    @property
    def conditions(self) -> dict[str, Condition]:
        """Every declared condition, in the file's order."""
        return self.settings.declared

    @property
    def schedule(self) -> Schedule:
        return self.settings.schedule

    @property
    def control(self) -> Control:
        return self.settings.control

    @property
    def stimulation(self) -> Stimulation:
        return self.settings.stimulation

    @property
    def trajectory(self) -> TrajectorySettings:
        return self.settings.trajectory

    @property
    def safety(self) -> Safety:
        return self.settings.safety

    @property
    def rig(self) -> Rig:
        return self.settings.rig

    @property
    def scheduled_conditions(self) -> tuple[Condition, ...]:
        """The declared conditions the schedule runs, in declaration order (the report's design)."""
        names = self.schedule.conditions or ()
        return tuple(c for c in self.conditions.values() if c.name in names)

    def derive(self, changes: Mapping[str, Any]) -> Protocol:
        """A changed protocol, its text rewritten (comments kept) and validated anew, its hash
        recomputed. Keys are dotted TOML paths in the file's own units, e.g. ``{"control.pd.kp": 10}``
        or ``{"rig.cohort_seed": 7}``; a declared key the file leaves out (``schedule.conditions``) is
        added. The trajectory stays the one this protocol pinned unless ``trajectory.file`` changes."""
        doc = tomlkit.parse(self.text)
        for dotted, value in changes.items():
            *tables, key = dotted.split(".")
            table: Any = doc
            for i, name in enumerate(tables):
                if not isinstance(table, Mapping) or name not in table:
                    raise _unknown_key(self.path, ".".join(tables[: i + 1]), tables[:i])
                table = table[name]
            declared = section_model(ProtocolFile, tuple(tables))
            # a condition's params are the controller's own (it checks them), any key may be set
            params = len(tables) == 3 and tables[0] == "conditions" and tables[2] == "params"
            known = params or key in table or (declared is not None and key in keys_of(declared))
            if not isinstance(table, MutableMapping) or not known:
                raise _unknown_key(self.path, dotted, tables)
            table[key] = value
        pinned = None if "trajectory.file" in changes else self.trajectory.csv_text
        return parse_protocol(tomlkit.dumps(doc), self.path, trajectory_text=pinned)

    def save(self, path: Path) -> Path:
        """Write this protocol's text to ``path`` and its pinned trajectory beside it (where its ``file``
        key is relative), so that loading ``path`` gives this very protocol (same hash)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        key = Path(self.trajectory.source)
        files = {path: self.text}
        if not key.is_absolute():
            files[path.parent / key] = self.trajectory.csv_text
        for target, content in files.items():
            if not target.exists() or target.read_text(encoding="utf-8") != content:
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(content, encoding="utf-8")
        if load_protocol(path).sha256 != self.sha256:
            raise ConfigError(
                f"{path} does not load as the protocol it was written from (its trajectory "
                f"{self.trajectory.file} changed on disk)",
                hint="restore the trajectory file, or give the protocol a trajectory path beside it",
            )
        return path

    def check_identity(self) -> None:
        """Refuse a protocol whose values are not those of its own text (it would be recorded as a
        protocol it does not run)."""
        if parse_protocol(self.text, self.path, trajectory_text=self.trajectory.csv_text) != self:
            raise ConfigError(
                f"this protocol ({self.path.name}) was changed without its text: a session would record "
                "a protocol it does not run",
                hint="change a protocol with protocol.derive({...}), which rewrites its text and hash",
            )


def _unknown_key(path: Path, dotted: str, tables: list[str]) -> ConfigError:
    section = section_model(ProtocolFile, tuple(tables))
    known = sorted(keys_of(section)) if section is not None else []
    close = difflib.get_close_matches(dotted.rsplit(".", 1)[-1], known, n=1)
    return ConfigError(
        f"{path.name} has no key {dotted}" + (f" (did you mean {close[0]}?)" if close else ""),
        hint="name a declared key as a dotted path, e.g. control.pd.kp (`fesexo protocol show` lists them)",
    )


def protocol_sha256(text: str, trajectory_csv: str) -> str:
    """What identifies a protocol as run: its text and the trajectory's contents."""
    h = hashlib.sha256(text.encode())
    h.update(b"\0trajectory\0")
    h.update(trajectory_csv.encode())
    return h.hexdigest()


def parse_protocol(text: str, path: Path, trajectory_text: str | None = None) -> Protocol:
    """Validate protocol text (read from ``path``) into a Protocol; raise ConfigError on any flaw.

    The trajectory CSV is read from disk, or given as ``trajectory_text`` (a derived protocol, or one
    rebuilt from a session file, keeps the trajectory it pinned)."""
    settings = validate_file(read_toml(text, path), path, trajectory_text)
    return Protocol(path, text, protocol_sha256(text, settings.trajectory.csv_text), settings)


def load_protocol(path: str | Path | None = None) -> Protocol:
    """Load and validate a protocol file (the default study when ``path`` is None)."""
    p = Path(path) if path is not None else default_protocol_path()
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"protocol file {p} does not exist",
            hint="give the path of a .toml protocol (`fesexo protocol show --toml` prints the default)",
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(
            f"cannot read protocol file {p}: {exc}", hint="give a readable UTF-8 TOML file"
        ) from exc
    return parse_protocol(text, p)
