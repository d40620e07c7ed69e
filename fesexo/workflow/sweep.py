"""A parameter sweep: protocol changes (a grid or a list of points) × a virtual cohort.

Each point is a derived protocol (its text rewritten and its hash recomputed), written into the point's
own folder beside the point's session files; each subject of each point is one task of the cohort
executor (fesexo.workflow.cohort). The folder is the sweep's record and makes it resumable: a rerun
derives the same points, finds their protocols and sessions, and runs only what is missing.

    sweep/
      sweep.json                    the base protocol's hash and every point's changes
      <point>/protocol.toml         the point's protocol (and its trajectory beside it)
      <point>/sessions/V01.h5 …     its subjects' sessions
      summary.csv, pareto.png       written by `fesexo sweep` at the end (fesexo.analysis.sweep)
"""

from __future__ import annotations

import itertools
import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fesexo.errors import ConfigError
from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import session_path
from fesexo.workflow.cohort import SubjectTask

MANIFEST = "sweep.json"
_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]+")


@dataclass(frozen=True)
class SweepPoint:
    """One point: its name (its folder), its changes (dotted keys in the file's units) and protocol."""

    name: str
    changes: dict[str, Any]
    protocol: Protocol

    def folder(self, root: Path) -> Path:
        return root / self.name

    def sessions(self, root: Path) -> Path:
        return root / self.name / "sessions"


def _value(text: str, key: str) -> Any:
    """A TOML value as written in a protocol file (a number, true/false, a quoted string, an array)."""
    try:
        return tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        raise ConfigError(
            f"{key}: {text!r} is not a TOML value",
            hint='write numbers as 10 or 0.5, booleans as true/false, strings in quotes ("osqp")',
        ) from None


def _split(item: str, option: str) -> tuple[str, str]:
    key, sep, values = item.partition("=")
    if not sep or not key.strip() or not values.strip():
        raise ConfigError(
            f"{option} {item!r} is not KEY=VALUE", hint=f"e.g. {option} control.mpc.r_du_fes=10,100"
        )
    return key.strip(), values


def grid_points(grid: list[str]) -> list[dict[str, Any]]:
    """Every combination of ``KEY=V1,V2,…`` items (one point per combination, keys in the order given)."""
    axes: list[tuple[str, list[Any]]] = []
    for item in grid:
        key, values = _split(item, "--grid")
        if any(key == k for k, _ in axes):
            raise ConfigError(f"--grid names {key} twice", hint="give each key once, its values after it")
        axes.append((key, [_value(v, key) for v in values.split(",")]))
    keys = [k for k, _ in axes]
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*[v for _, v in axes])]


def listed_point(item: str) -> dict[str, Any]:
    """One point given as ``KEY=V KEY=V …`` (space-separated changes)."""
    return dict((key, _value(v, key)) for key, v in (_split(part, "--point") for part in item.split()))


def point_name(changes: dict[str, Any]) -> str:
    """The point's folder name, from its changes: the last part of each key (the whole key where two
    keys end alike) and its value, e.g. ``r_du_fes=10_r_m_exo=3``; ``base`` for no change."""
    if not changes:
        return "base"
    tails = [k.rsplit(".", 1)[-1] for k in changes]
    parts = []
    for (key, value), tail in zip(changes.items(), tails, strict=True):
        label = tail if tails.count(tail) == 1 else key
        shown = json.dumps(value) if not isinstance(value, str) else value
        parts.append(f"{label}={shown}")
    return _UNSAFE.sub("-", "_".join(parts)).strip("-")[:120]


def plan_sweep(base: Protocol, points: list[dict[str, Any]]) -> list[SweepPoint]:
    """Each point's derived protocol (a bad key or value fails here, before anything is written)."""
    if base.rig.kind != "sim":
        raise ConfigError(
            f"{base.path} names a {base.rig.kind} rig; a sweep runs on the simulated rig",
            hint='use a protocol with [rig] kind = "sim"',
        )
    if not points:
        raise ConfigError("a sweep needs points", hint="give --grid KEY=V1,V2 or --point 'KEY=V KEY=V'")
    planned: dict[str, SweepPoint] = {}
    for changes in points:
        name = point_name(changes)
        if name in planned:
            raise ConfigError(f"the point {name} is given twice", hint="give each point once")
        planned[name] = SweepPoint(name, changes, base.derive(changes))
    return list(planned.values())


def write_sweep(root: Path, base: Protocol, points: list[SweepPoint]) -> None:
    """Each point's protocol into its folder and the manifest; a point folder whose protocol differs
    (the base protocol changed since) is refused: its sessions belong to the other protocol."""
    for p in points:
        existing = p.folder(root) / "protocol.toml"
        if existing.exists() and load_protocol(existing).sha256 != p.protocol.sha256:
            raise ConfigError(
                f"{existing} holds another protocol than this sweep's point {p.name} (the base protocol or "
                "its trajectory changed since)",
                hint="sweep into a new --sessions folder, or restore the protocol the sweep started with",
            )
    for p in points:
        p.protocol.save(p.folder(root) / "protocol.toml")
        p.sessions(root).mkdir(parents=True, exist_ok=True)
    manifest = root / MANIFEST
    known: dict[str, Any] = json.loads(manifest.read_text()) if manifest.exists() else {"points": {}}
    known["base_protocol_sha256"] = base.sha256
    known["points"].update({p.name: p.changes for p in points})
    tmp = manifest.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(known, indent=2) + "\n")
    tmp.replace(manifest)


def sweep_tasks(root: Path, points: list[SweepPoint], subjects: list[str]) -> list[SubjectTask]:
    """One task per subject per point. A point whose protocol calibrates as an earlier point's does
    (Protocol.calibration_sha256: it changes trial settings only) shares that point's calibration of
    each subject: its tasks name the earlier point's sessions (``calibration_from``) and run after them."""
    first_of: dict[str, SweepPoint] = {}
    tasks = []
    for p in points:
        donor = first_of.setdefault(p.protocol.calibration_sha256, p)
        for s in subjects:
            source = "" if donor is p else str(session_path(donor.sessions(root), s))
            tasks.append(
                SubjectTask(
                    f"{p.name}/{s}", s, str(p.folder(root) / "protocol.toml"), str(p.sessions(root)), source
                )
            )
    return tasks
