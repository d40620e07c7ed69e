"""The subject's session file: one HDF5 file, always complete and readable on disk, and the
``Session`` object, the only owner of its layout (no other module names an HDF5 group).

Every update is atomic: the current file is copied beside itself, the copy is changed, flushed
and fsync'ed, then renamed over the original. A crash, Ctrl-C or kill at any moment leaves either
the old or the new file — never a half-written one — and a reader that has the file open keeps
a consistent view. Readers need only h5py; every dataset carries its unit.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from fesexo import __version__
from fesexo.errors import ConfigError, SessionError
from fesexo.protocol import Condition, Protocol, parse_protocol, scheduled_conditions

FORMAT_VERSION = 2  # 2: the trajectory as run is stored, and the protocol hash covers it
STEPS = ("zero", "gravity", "recruitment", "torque-map")
_STEP_GROUPS = {
    "zero": "calibration/zero",
    "gravity": "calibration/gravity",
    "recruitment": "calibration/recruitment",
    "torque-map": "calibration/torque_map",
}
# what an unfinished run of a step has measured so far, kept outside /calibration (which holds only
# finished steps, and is what a shared calibration copies)
IN_PROGRESS = "calibration_in_progress"
_IN_PROGRESS_GROUPS = {
    "recruitment": f"{IN_PROGRESS}/recruitment",
    "torque-map": f"{IN_PROGRESS}/torque_map",
}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


SUBJECT_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}")


def session_path(sessions_dir: Path, subject_id: str) -> Path:
    """The subject's session file; the id must be a plain name (it becomes a file name)."""
    if not SUBJECT_ID.fullmatch(subject_id):
        raise ConfigError(
            f"subject id {subject_id!r} is not a plain name",
            hint="use 1–32 letters, digits, '-' or '_', starting with a letter or digit (e.g. S01)",
        )
    return Path(sessions_dir) / f"{subject_id}.h5"


COMPRESS_FROM = 1024  # numeric datasets this long or longer are stored chunked and compressed
CHUNK_SAMPLES = 65_536  # a trial's series is one chunk (a 13 s trial: 13 001 samples): fewest headers
GZIP_LEVEL = 3  # of 9: 6 saves 3.5 % more of a session at 1.7× the compression time (9: 1 % more again)


def _dataset(group: h5py.Group, name: str, data: Any, unit: str) -> h5py.Dataset:
    """Create (or replace) a dataset with its unit attribute. Long numeric series (every sample of a
    trial or a calibration sequence) are chunked and compressed losslessly (shuffle + gzip, both
    built into HDF5, so plain h5py reads them): the values read back are the values written."""
    if name in group:
        del group[name]
    if isinstance(data, list | tuple) and data and isinstance(data[0], str):
        ds = group.create_dataset(name, data=np.array(data, dtype=h5py.string_dtype("utf-8")))
    else:
        array = np.asarray(data)
        if array.ndim == 1 and array.size >= COMPRESS_FROM and array.dtype.kind in "biuf":
            ds = group.create_dataset(
                name,
                data=array,
                chunks=(min(array.size, CHUNK_SAMPLES),),
                shuffle=True,
                compression="gzip",
                compression_opts=GZIP_LEVEL,
            )
        else:
            ds = group.create_dataset(name, data=array)
    ds.attrs["unit"] = unit
    return ds


def _content_sha256(data: Any) -> str:
    array = np.ascontiguousarray(data)
    return hashlib.sha256(array.dtype.str.encode() + array.tobytes()).hexdigest()


def _link_same(trials: h5py.Group, g: h5py.Group, name: str, digest: str) -> bool:
    """Where an earlier trial holds exactly these values (``digest``: their _content_sha256) under
    ``name`` (the trial's time base and reference are the session's), the new trial's dataset is a
    hard link to it: stored once, read as its own by plain h5py."""
    for other in trials.values():
        if other.name != g.name and name in other and other[name].attrs.get("content_sha256") == digest:
            g[name] = other[name]
            return True
    return False


def _map_points(group: h5py.Group, muscle: str, theta_rad: Any, max_torque_nm: Any) -> h5py.Group:
    """One muscle's torque-map points under ``group`` (the finished step's and the kept visits' layout)."""
    g = group.create_group(muscle)
    _dataset(g, "theta", theta_rad, "rad")
    _dataset(g, "max_torque", max_torque_nm, "N*m")
    return g


def _replace_group(f: h5py.File, path: str) -> h5py.Group:
    """An empty group at this path (a redone step replaces what the step wrote before)."""
    if path in f:
        del f[path]
    return f.create_group(path)


def _write_recruitment_record(g: h5py.Group, r: RecruitmentRecord) -> None:
    _dataset(g, "t", r.t_s, "s")
    _dataset(g, "pw", r.pw_s, "s")
    _dataset(g, "tau_exo", r.tau_exo_nm, "N*m")
    _dataset(g, "theta", r.theta_rad, "rad")
    _dataset(g, "event_kind", [e[0] for e in r.events], "")
    _dataset(g, "event_start", [e[1] for e in r.events], "s")
    _dataset(g, "event_duration", [e[2] for e in r.events], "s")
    _dataset(g, "ramp_pw", r.ramp_pw_s, "s")
    _dataset(g, "ramp_static_torque", r.ramp_static_nm, "N*m")
    _dataset(g, "ramp_raw_torque", r.ramp_raw_nm, "N*m")
    _write_tree(g.create_group("fit"), r.fit)


def _read_recruitment(group: h5py.Group) -> dict[str, RecruitmentRecord]:
    return {
        m: RecruitmentRecord(
            g["t"][()],
            g["pw"][()],
            g["tau_exo"][()],
            g["theta"][()],
            [
                (_text(k), float(a), float(d))
                for k, a, d in zip(
                    g["event_kind"][()], g["event_start"][()], g["event_duration"][()], strict=True
                )
            ],
            g["ramp_pw"][()],
            g["ramp_static_torque"][()],
            g["ramp_raw_torque"][()],
            _read_tree(g["fit"]),
        )
        for m, g in group.items()
        if isinstance(g, h5py.Group)
    }


def _delete(f: h5py.File, path: str) -> None:
    """Remove ``path``, and the in-progress group once it holds nothing more."""
    if path in f:
        del f[path]
    if IN_PROGRESS in f and not len(f[IN_PROGRESS]):
        del f[IN_PROGRESS]


def _write_tree(group: h5py.Group, values: dict[str, Any]) -> None:
    """Nested dict of numbers and strings -> subgroups and attributes (no pickling, ever)."""
    for key, value in values.items():
        if isinstance(value, dict):
            _write_tree(group.require_group(key), value)
        elif isinstance(value, list | tuple):
            group.attrs[key] = np.asarray(value, dtype=float) if value else np.zeros(0)
        elif value is None:
            continue
        else:
            group.attrs[key] = value


def _read_tree(group: h5py.Group) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in group.attrs.items():
        if isinstance(value, np.ndarray):
            out[key] = value.tolist()
        elif isinstance(value, np.generic):
            out[key] = value.item()
        elif isinstance(value, bytes):
            out[key] = value.decode()
        else:
            out[key] = value
    for key, item in group.items():
        if isinstance(item, h5py.Group):
            out[key] = _read_tree(item)
    return out


_held: dict[Path, int] = {}  # sessions this process records now (recording() nests within a process)


@contextmanager
def recording(path: Path) -> Iterator[None]:
    """While inside, this process is the only one recording the session at ``path``: an exclusive lock
    on a file beside it (``.<name>.lock``, naming the holder), which the kernel releases when the
    process ends, however it ends — a worker that died leaves its subject free for the next."""
    key = Path(path).resolve()
    if _held.get(key):
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    lock = key.with_name(f".{key.name}.lock")
    try:
        key.parent.mkdir(parents=True, exist_ok=True)  # (the session's folder is made with its first file)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise SessionError(
            f"cannot lock {path} for recording: {exc}", hint="give --sessions a folder you may write to"
        ) from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            raise SessionError(
                f"{key.name} is being recorded by another process ({holder})",
                hint="a session is recorded by one process at a time: let the other finish or stop it, "
                "then run again (it resumes)",
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{socket.gethostname()}:{os.getpid()}\n".encode(), 0)
        _held[key] = 1
        try:
            yield
        finally:
            del _held[key]
    finally:
        os.close(fd)  # releases the lock


def subjects_in(folder: Path) -> list[str]:
    """The subject ids of the session files in a folder (none if it is not one)."""
    return sorted(p.stem for p in Path(folder).glob("*.h5")) if Path(folder).is_dir() else []


def sessions_folder(folder: Path, create: bool) -> Path:
    """A usable folder of session files, checked before anything is asked or written: it must not be a
    file, and (with create, for commands that write sessions) it must be writable or creatable; it is
    made only when the first session file is."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ConfigError(
            f"--sessions {folder} is a file, not a folder of session files",
            hint="give a folder (it is created if missing), e.g. --sessions sessions",
        )
    if create:
        writable_folder(folder, "session files", "--sessions")
    return folder


def writable_folder(folder: Path, what: str, option: str) -> None:
    """Refuse, before any work, a folder that cannot be written: the nearest part of its path that
    exists must be a folder this process may write to (the rest is made when the first file is)."""
    existing = next(p for p in (folder, *folder.resolve().parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(
            f"cannot write {what} to {folder}: {existing} is not a writable folder",
            hint=f"give {option} a folder you may write to",
        )


@contextmanager
def _open_session(path: Path, subject_id: str | None = None) -> Iterator[h5py.File]:
    """Open a session file read-only, checking that it is a fesexo session fesexo can read."""
    if not path.is_file():
        subject = subject_id or path.stem
        others = subjects_in(path.parent)
        where = f" --sessions {path.parent}" if path.parent != Path("sessions") else ""
        found = f"; subjects in {path.parent}: {', '.join(others)}" if others else f"; {path.parent} has none"
        raise SessionError(
            f"no session file {path}{found}",
            hint=f"calibrate {subject} first: fesexo calibrate --subject {subject}{where}"
            + (", or give one of the subjects listed" if others else ""),
        )
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise SessionError(
            f"{path} is not a readable HDF5 file ({exc})",
            hint="restore the file from backup, or move it away and start a new session",
        ) from exc
    try:
        version = f.attrs.get("format_version")
        if version is None or "subject" not in f:
            raise SessionError(
                f"{path} is not a fesexo session file",
                hint="give the session file written by fesexo calibrate",
            )
        if int(version) > FORMAT_VERSION:
            raise SessionError(
                f"{path} has session format {int(version)}; this fesexo reads up to {FORMAT_VERSION}",
                hint="upgrade fesexo to read this session",
            )
        stored = str(f["subject"].attrs.get("id", ""))
        if subject_id is not None and stored != subject_id:
            raise SessionError(
                f"{path} belongs to subject {stored!r}, not {subject_id!r}",
                hint="check --subject and --sessions; never rename session files",
            )
        yield f
    finally:
        f.close()


def _check_protocol(f: h5py.File, path: Path, protocol: Protocol) -> None:
    """Refuse to continue a session with anything but the protocol it started with: its text and its
    trajectory's contents (the hash covers both)."""
    if str(f.attrs.get("protocol_sha256", "")) == protocol.sha256:
        return
    version = int(f.attrs.get("format_version", 0))
    if version < 2:
        raise SessionError(
            f"{path} was recorded by an older fesexo (session format {version}), whose protocol record "
            "does not cover the trajectory",
            hint="finish the session with the fesexo that started it, or start a new session",
        )
    stored = f["protocol"][()]
    stored_text = stored.decode() if isinstance(stored, bytes) else str(stored)
    if stored_text == protocol.text:
        raise SessionError(
            f"trajectory file {protocol.trajectory.file} is not the trajectory {path.name} was recorded "
            "with (its contents changed)",
            hint=f"put back the file the session started with (a copy is in {path.name} at "
            "/protocol_trajectory), or start a new session",
        )
    raise SessionError(
        f"{path} was recorded with a different protocol",
        hint="use the protocol the session started with (it is stored in the file)",
    )


def _steps_done(f: h5py.File) -> list[str]:
    return [
        s for s in STEPS if _STEP_GROUPS[s] in f and bool(f[_STEP_GROUPS[s]].attrs.get("complete", False))
    ]


TRIAL_DATASETS: dict[str, str] = {  # the per-sample datasets of a trial, with their units
    "t": "s",
    "phase": "",
    "theta": "rad",
    "theta_d": "rad",
    "theta_dot": "rad/s",
    "tau_exo": "N*m",
    "tau_fes_cmd": "N*m",
    "tau_fes_est": "N*m",
    "pw_biceps": "s",
    "pw_triceps": "s",
    "solve_time": "s",  # latency of the MPC plan asked for at the sample: modelled in lockstep
    "flags": "",
    "late": "s",
    "solve_time_host": "s",  # the host's computation time of that plan (host-dependent)
    "cost_shift": "",  # how far the MPC's input cost has shifted toward the exo (0 … 1; NaN: no MPC)
    "tau_fes_delivered_est": "N*m",  # the FES torque the controller estimates delivered (NaN: none)
    "fes_gain_biceps": "",  # the controller's online gain on the calibrated R(θ) (NaN: none)
    "fes_gain_triceps": "",
}
TRUTH_DATASETS: dict[str, str] = {  # a simulated trial's truth at its samples (never read by a controller)
    "theta_forearm": "rad",  # the forearm's own angle (the encoder sees the exo's link)
    "tau_biceps": "N*m",  # the torque each muscle delivers at the elbow (biceps ≥ 0, triceps ≤ 0)
    "tau_triceps": "N*m",
    "torque_scale_biceps": "",  # its strength against its fresh self: fatigue × drift × potentiation
    "torque_scale_triceps": "",
}
# the same in every trial of a session (its time base, the phases and the reference, from the trajectory
# and the subject's resting angle): stored once, each later trial's dataset a hard link (_link_same)
SHARED_TRIAL_DATASETS = frozenset({"t", "phase", "theta_d"})
SAMPLE_COLUMNS = {  # trials_frame(per="sample"): column -> (dataset, unit)
    "t_s": ("t", "s"),
    "phase": ("phase", ""),
    "theta_rad": ("theta", "rad"),
    "theta_d_rad": ("theta_d", "rad"),
    "theta_dot_rad_s": ("theta_dot", "rad/s"),
    "tau_exo_nm": ("tau_exo", "N·m"),
    "tau_fes_cmd_nm": ("tau_fes_cmd", "N·m"),
    "tau_fes_est_nm": ("tau_fes_est", "N·m"),
    "pw_biceps_s": ("pw_biceps", "s"),
    "pw_triceps_s": ("pw_triceps", "s"),
    "solve_time_s": ("solve_time", "s"),
    "flags": ("flags", ""),
    "late_s": ("late", "s"),
    "solve_time_host_s": ("solve_time_host", "s"),
    "cost_shift": ("cost_shift", ""),
    "tau_fes_delivered_est_nm": ("tau_fes_delivered_est", "N·m"),
    "fes_gain_biceps": ("fes_gain_biceps", ""),
    "fes_gain_triceps": ("fes_gain_triceps", ""),
}
Event = tuple[float, str, str]  # (rig time s, kind, detail)


@dataclass(frozen=True)
class TrialInfo:
    """One trial attempt as recorded: its attributes (the samples are read with ``trial_arrays``)."""

    number: str  # the attempt's group name, "01", "02", ...
    condition: str
    status: str  # complete | aborted
    schedule_index: int
    detail: str
    rms_error_deg: float
    mean_sq_tau_exo_nm2: float
    deadline_misses: int
    wall_s: float
    finished: str
    wire_trace: str = ""  # the file (beside the session) that traced the wire during it, if one did


@dataclass(frozen=True)
class RecruitmentRecord:
    """One muscle's recruitment sequence as run and analysed (SI units), and its fitted curve."""

    t_s: np.ndarray
    pw_s: np.ndarray
    tau_exo_nm: np.ndarray
    theta_rad: np.ndarray
    events: list[tuple[str, float, float]]  # (kind, start s, duration s)
    ramp_pw_s: np.ndarray
    ramp_static_nm: np.ndarray
    ramp_raw_nm: np.ndarray
    fit: dict[str, Any]


@dataclass(frozen=True)
class TorqueMapRecord:
    """One muscle's 24 maximum-torque points (signed) and its fitted GPR's numbers."""

    theta_rad: np.ndarray
    max_torque_nm: np.ndarray
    fit: dict[str, Any]


def _new_session_path(path: Path) -> Path:
    """The path of a session about to be created: refused if one is there (never recorded twice)."""
    path = Path(path)
    if path.exists():
        raise SessionError(
            f"session file {path} already exists",
            hint="rerun without changing it to resume, or choose another subject id",
        )
    return path


def _init_file(f: h5py.File, protocol: Protocol) -> None:
    """A new session file's own parts: its format, the protocol as run and an empty events log."""
    text = h5py.string_dtype("utf-8")
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["fesexo_version"] = __version__
    f.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    f.attrs["protocol_sha256"] = protocol.sha256
    f.create_dataset("protocol", data=protocol.text, dtype=text)
    trajectory = f.create_dataset("protocol_trajectory", data=protocol.trajectory.csv_text, dtype=text)
    trajectory.attrs["file"] = protocol.trajectory.file.name
    trajectory.attrs["unit"] = ""  # CSV text (its own columns say their units)
    events = f.create_group("events")
    for name, unit in (("time", "s"), ("kind", ""), ("detail", "")):
        dtype = float if name == "time" else text
        events.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype).attrs["unit"] = unit


class Session:
    """One subject's session file, the only owner of its layout: creating and opening it, the atomic
    durable update, and typed reads and writes of every part.

    Each write is atomic and durable before it returns (old file or new file on disk, nothing
    between); each read opens the file briefly, read-only, so readers never hold it while it is
    rewritten. Strings are UTF-8; every dataset carries its unit.
    """

    def __init__(self, path: Path, subject_id: str) -> None:
        self.path = Path(path)
        self.subject_id = subject_id

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(
        cls,
        path: Path,
        subject_id: str,
        protocol: Protocol,
        subject_attrs: dict[str, Any],
        truth: dict[str, Any] | None,
    ) -> Session:
        """A new session file; refuses to overwrite one that exists (a session is never recorded twice),
        and a protocol that differs from its own text (it would record what it does not run)."""
        path = _new_session_path(path)

        def fill(f: h5py.File) -> None:
            _write_tree(f.create_group("subject"), {"id": subject_id, **subject_attrs})
            if truth is not None:
                _write_tree(f.create_group("simulator/truth"), truth)

        return cls._new(path, subject_id, protocol, fill)

    @classmethod
    def create_with_calibration(cls, path: Path, protocol: Protocol, donor: Session) -> Session:
        """A new session of ``donor``'s subject under ``protocol`` that starts where the donor's
        calibration ended: its subject details, simulator truth and calibration steps copied, the donor
        named in the file (``calibration_source``). Refused unless the donor's calibration is complete
        and ``protocol`` calibrates as the donor's protocol does (Protocol.calibration_sha256): on the
        simulated rig the copy is then the calibration ``protocol`` would run, number for number."""
        path = _new_session_path(path)
        if donor.protocol().calibration_sha256 != protocol.calibration_sha256:
            raise SessionError(
                f"{donor.path} was calibrated under settings that differ from this protocol's calibration",
                hint="share a calibration only between protocols that differ in trial settings "
                "(conditions, schedule, trajectory, controllers); calibrate this one itself",
            )
        missing = donor.steps_missing()
        if missing:
            raise SessionError(
                f"{donor.path} has no complete calibration to share (missing {', '.join(missing)})",
                hint=f"finish it first: fesexo calibrate --subject {donor.subject_id}",
            )

        def fill(f: h5py.File) -> None:
            with donor._read() as source:
                for group in ("subject", "simulator/truth", "calibration"):
                    if group in source:
                        source.copy(source[group], f, name=group)
                f.attrs["calibration_source_file"] = donor.path.name
                f.attrs["calibration_source_protocol_sha256"] = _text(source.attrs["protocol_sha256"])

        return cls._new(path, donor.subject_id, protocol, fill)

    @classmethod
    def _new(
        cls, path: Path, subject_id: str, protocol: Protocol, fill: Callable[[h5py.File], None]
    ) -> Session:
        """Write a new session file in one atomic step: its own parts (_init_file), then ``fill``'s;
        refuses a protocol that differs from its own text (it would record what it does not run)."""
        protocol.check_identity()
        path.parent.mkdir(parents=True, exist_ok=True)
        session = cls(path, subject_id)

        def init(f: h5py.File) -> None:
            _init_file(f, protocol)
            fill(f)

        session._atomic(init, new=True)
        return session

    @classmethod
    def open(cls, path: Path, subject_id: str | None = None) -> Session:
        """An existing session file, checked now: a fesexo session of a format this fesexo reads, and
        the given subject's (when one is given)."""
        with _open_session(Path(path), subject_id) as f:
            stored = _text(f["subject"].attrs.get("id", ""))
        return cls(Path(path), subject_id or stored)

    @contextmanager
    def _read(self) -> Iterator[h5py.File]:
        with _open_session(self.path, self.subject_id) as f:
            yield f

    # ------------------------------------------------------------------ reads
    def check_protocol(self, protocol: Protocol) -> None:
        """Refuse to go on with anything but the protocol (text and trajectory) the session started with."""
        with self._read() as f:
            _check_protocol(f, self.path, protocol)

    @property
    def protocol_sha256(self) -> str:
        with self._read() as f:
            return _text(f.attrs.get("protocol_sha256", ""))

    def protocol_text(self) -> tuple[str, str]:
        """(protocol TOML, trajectory CSV) as the session ran them."""
        with self._read() as f:
            trajectory = _text(f["protocol_trajectory"][()]) if "protocol_trajectory" in f else ""
            return _text(f["protocol"][()]), trajectory

    def protocol(self) -> Protocol:
        """The protocol as the session ran it (its text and trajectory, as stored)."""
        text, csv = self.protocol_text()
        return parse_protocol(text, self.path, trajectory_text=csv or None)

    def conditions(self) -> tuple[Condition, ...]:
        """The conditions this session's protocol schedules, as it declares them."""
        text, _csv = self.protocol_text()
        return scheduled_conditions(text, self.path)

    def steps_done(self) -> list[str]:
        with self._read() as f:
            return _steps_done(f)

    def steps_missing(self) -> list[str]:
        """The calibration steps (STEPS, in order) not done yet; empty when the calibration is complete."""
        done = self.steps_done()
        return [s for s in STEPS if s not in done]

    def calibration_source(self) -> tuple[str, str] | None:
        """Where this session's calibration was copied from (Session.create_with_calibration): the
        donor session's file name and its protocol's hash; None for a calibration run here."""
        with self._read() as f:
            if "calibration_source_file" not in f.attrs:
                return None
            a = f.attrs
            return _text(a["calibration_source_file"]), _text(a["calibration_source_protocol_sha256"])

    def subject(self) -> dict[str, Any]:
        """The subject's details as entered (id, forearm measures in m, rig, checklist)."""
        with self._read() as f:
            return _read_tree(f["subject"])

    def truth(self) -> dict[str, Any] | None:
        """A simulated subject's true parameters (evaluation only), None for a real subject."""
        with self._read() as f:
            return _read_tree(f["simulator/truth"]) if "simulator/truth" in f else None

    def joint_zero(self) -> dict[str, Any]:
        """The zeroing step's drive-to-joint mapping (fesexo.hardware.joint.JointZero.to_dict)."""
        with self._read() as f:
            return _read_tree(_step(f, "zero")["mapping"])

    def gravity_fit(self) -> dict[str, Any]:
        with self._read() as f:
            return _read_tree(_step(f, "gravity")["fit"])

    def recruitment_fits(self) -> dict[str, dict[str, Any]]:
        with self._read() as f:
            group = _step(f, "recruitment")
            return {m: _read_tree(group[m]["fit"]) for m in group if isinstance(group[m], h5py.Group)}

    def recruitment(self) -> dict[str, RecruitmentRecord]:
        """Every muscle's recruitment sequence and analysis as recorded (see ``recruitment_fits`` for the
        curves alone)."""
        with self._read() as f:
            return _read_recruitment(_step(f, "recruitment"))

    def recruitment_in_progress(self) -> dict[str, RecruitmentRecord]:
        """The muscles an unfinished run of the recruitment step has already measured (each kept as it
        finished, so a stop in one muscle's sequence does not lose another's); empty if none."""
        with self._read() as f:
            where = _IN_PROGRESS_GROUPS["recruitment"]
            return _read_recruitment(f[where]) if where in f else {}

    def torque_maps(self) -> dict[str, TorqueMapRecord]:
        with self._read() as f:
            group = _step(f, "torque-map")
            return {
                m: TorqueMapRecord(
                    group[m]["theta"][()], group[m]["max_torque"][()], _read_tree(group[m]["fit"])
                )
                for m in group
                if isinstance(group[m], h5py.Group)
            }

    def schedule(self) -> list[str]:
        """The randomized trial order, [] before the first run."""
        with self._read() as f:
            return [_text(c) for c in f["schedule/conditions"][()]] if "schedule" in f else []

    def trials(self) -> list[TrialInfo]:
        """Every trial attempt in order, complete or aborted."""
        with self._read() as f:
            return [_trial_info(name, g) for name, g in sorted(f["trials"].items())] if "trials" in f else []

    def trial_statuses(self) -> list[tuple[int, str]]:
        """(schedule slot, status) of every trial attempt in order: what resuming and progress reports
        need, read without the rest of each attempt's attributes (a third of ``trials``' time)."""
        with self._read() as f:
            if "trials" not in f:
                return []
            return [
                (int(g.attrs["schedule_index"]), _text(g.attrs["status"]))
                for _, g in sorted(f["trials"].items())
            ]

    def slot_status(self) -> dict[int, str]:
        """Per schedule slot, "complete" if any attempt completed, else the last attempt's status."""
        status: dict[int, str] = {}
        for slot, state in self.trial_statuses():
            if status.get(slot) != "complete":
                status[slot] = state
        return status

    def trial_arrays(
        self, names: tuple[str, ...] = tuple(TRIAL_DATASETS)
    ) -> dict[str, dict[str, np.ndarray]]:
        """The samples of every trial attempt (SI units, see TRIAL_DATASETS), by attempt number."""
        _known(names, TRIAL_DATASETS, "trial")
        with self._read() as f:
            if "trials" not in f:
                return {}
            # a dataset an older fesexo did not record reads as NaN (same length as the trial)
            return {
                n: {k: g[k][()] if k in g else np.full(g["t"].shape, np.nan) for k in names}
                for n, g in sorted(f["trials"].items())
            }

    def trial_truth(self, names: tuple[str, ...] = tuple(TRUTH_DATASETS)) -> dict[str, dict[str, np.ndarray]]:
        """The simulator's truth (those of TRUTH_DATASETS named) at each simulated trial's samples, by
        attempt number (empty for a real rig's trials and for files written before it was kept)."""
        _known(names, TRUTH_DATASETS, "truth")
        with self._read() as f:
            if "trials" not in f:
                return {}
            return {
                n: {k: g["truth"][k][()] for k in names if k in g["truth"]}
                for n, g in sorted(f["trials"].items())
                if "truth" in g
            }

    def events(self) -> list[Event]:
        with self._read() as f:
            ev = f["events"]
            return [
                (float(t), _text(k), _text(d))
                for t, k, d in zip(ev["time"][()], ev["kind"][()], ev["detail"][()], strict=True)
            ]

    def trials_frame(self, per: str = "trial") -> Any:
        """The trials as a pandas DataFrame. ``per="trial"``: one row per attempt (number, condition,
        status, schedule_index, rms_error_deg in deg, mean_sq_tau_exo_nm2 in N²·m², deadline_misses,
        wall_s in s, finished). ``per="sample"``: one row per sample of every attempt, the columns of
        SAMPLE_COLUMNS (SI units in their names) beside number and condition; ``frame.attrs["units"]``
        maps each column to its unit."""
        import pandas as pd  # only analysis needs it

        infos = self.trials()
        if per == "trial":
            frame = pd.DataFrame([vars(t) for t in infos], columns=list(TrialInfo.__dataclass_fields__))
            frame.attrs["units"] = {"rms_error_deg": "deg", "mean_sq_tau_exo_nm2": "N²·m²", "wall_s": "s"}
            return frame
        if per != "sample":
            raise ValueError(f"per must be 'trial' or 'sample', not {per!r}")
        arrays = self.trial_arrays()
        parts = []
        for info in infos:
            samples = arrays[info.number]
            part = pd.DataFrame({col: samples[name] for col, (name, _) in SAMPLE_COLUMNS.items()})
            part.insert(0, "condition", info.condition)
            part.insert(0, "number", info.number)
            parts.append(part)
        empty = pd.DataFrame(columns=["number", "condition", *SAMPLE_COLUMNS])
        frame = pd.concat(parts, ignore_index=True) if parts else empty
        frame.attrs["units"] = {col: unit for col, (_, unit) in SAMPLE_COLUMNS.items()}
        return frame

    # ------------------------------------------------------------------ writes
    def write_zero(self, mapping: dict[str, Any], reading_spread_rad: float) -> None:
        """The zeroing step: the drive-to-joint mapping taken at the reference posture, and how far
        the drive's readings there spread (the arm was held still if it is small)."""

        def write(f: h5py.File) -> None:
            g = _replace_group(f, _STEP_GROUPS["zero"])
            _write_tree(g.create_group("mapping"), mapping)
            g.attrs["reading_spread_rad"] = reading_spread_rad
            g.attrs["complete"] = True

        self._atomic(write)

    def write_gravity(
        self,
        target_rad: np.ndarray,
        theta_rad: np.ndarray,
        tau_nm: np.ndarray,
        raw_theta_rad: np.ndarray,
        raw_tau_exo_nm: np.ndarray,
        fit: dict[str, Any],
    ) -> None:
        """The gravity step: per hold its target, measured angle and torque; every raw sample; the fit."""

        def write(f: h5py.File) -> None:
            g = _replace_group(f, _STEP_GROUPS["gravity"])
            _dataset(g, "target_angle", target_rad, "rad")
            _dataset(g, "theta", theta_rad, "rad")
            _dataset(g, "tau", tau_nm, "N*m")
            raw = g.create_group("raw")
            _dataset(raw, "theta", raw_theta_rad, "rad")
            _dataset(raw, "tau_exo", raw_tau_exo_nm, "N*m")
            _write_tree(g.create_group("fit"), fit)
            g.attrs["complete"] = True

        self._atomic(write)

    def write_recruitment(self, muscles: dict[str, RecruitmentRecord]) -> None:
        """The recruitment step: every muscle's sequence, its ramps' analysis and its curve (what a run
        of the step kept in progress goes in the same update)."""

        def write(f: h5py.File) -> None:
            group = _replace_group(f, _STEP_GROUPS["recruitment"])
            for muscle, r in muscles.items():
                _write_recruitment_record(group.create_group(muscle), r)
            group.attrs["complete"] = True
            _delete(f, IN_PROGRESS)  # this step's, and a torque map's measured with the curves it replaces

        self._atomic(write)

    def keep_recruitment_in_progress(self, muscle: str, record: RecruitmentRecord) -> None:
        """One muscle's finished sequence, before the step is: a later run of the step takes it up
        instead of stimulating that muscle again. The step's own group is untouched (a step being
        redone keeps its last complete result until the new one is)."""

        def write(f: h5py.File) -> None:
            _write_recruitment_record(
                _replace_group(f, f"{_IN_PROGRESS_GROUPS['recruitment']}/{muscle}"), record
            )

        self._atomic(write)

    def keep_torque_map_in_progress(
        self, order_rad: list[float], theta_rad: dict[str, list[float]], max_torque_nm: dict[str, list[float]]
    ) -> None:
        """The torque map's points of the visits done so far, before the step is: a later run of the
        step takes them up instead of contracting the muscles at those angles again."""

        def write(f: h5py.File) -> None:
            group = _replace_group(f, _IN_PROGRESS_GROUPS["torque-map"])
            _dataset(group, "order", order_rad, "rad")
            for muscle in theta_rad:
                _map_points(group, muscle, theta_rad[muscle], max_torque_nm[muscle])

        self._atomic(write)

    def torque_map_in_progress(
        self,
    ) -> tuple[list[float], dict[str, list[float]], dict[str, list[float]]] | None:
        """(order, theta, max torque per muscle) of the visits an unfinished run of the torque-map step
        has done; None if none."""
        with self._read() as f:
            where = _IN_PROGRESS_GROUPS["torque-map"]
            if where not in f:
                return None
            group = f[where]
            muscles = [m for m in group if isinstance(group[m], h5py.Group)]
            return (
                [float(x) for x in group["order"][()]],
                {m: [float(x) for x in group[m]["theta"][()]] for m in muscles},
                {m: [float(x) for x in group[m]["max_torque"][()]] for m in muscles},
            )

    def discard_in_progress(self, step: str) -> None:
        """Forget what an unfinished run of ``step`` measured (a redo starts afresh)."""
        where = _IN_PROGRESS_GROUPS[step]
        with self._read() as f:
            if where not in f:
                return
        self._atomic(lambda f: _delete(f, where))

    def write_torque_map(self, order_rad: np.ndarray, muscles: dict[str, TorqueMapRecord]) -> None:
        """The torque-map step: the angles in the order visited, each muscle's points and its GPR."""

        def write(f: h5py.File) -> None:
            group = _replace_group(f, _STEP_GROUPS["torque-map"])
            _dataset(group, "order", order_rad, "rad")
            for muscle, r in muscles.items():
                g = _map_points(group, muscle, r.theta_rad, r.max_torque_nm)
                _write_tree(g.create_group("fit"), r.fit)
            group.attrs["complete"] = True
            _delete(f, _IN_PROGRESS_GROUPS["torque-map"])

        self._atomic(write)

    def write_schedule(self, conditions: list[str], seed: int) -> None:
        def write(f: h5py.File) -> None:
            g = f.create_group("schedule")
            _dataset(g, "conditions", conditions, "")
            g.attrs["seed"] = seed

        self._atomic(write)

    def write_trial(
        self,
        attempt: int,
        info: TrialInfo,
        arrays: dict[str, np.ndarray],
        events: list[Event],
        truth: dict[str, np.ndarray] | None = None,
    ) -> None:
        """One trial attempt (its samples, see TRIAL_DATASETS, and attributes) and the events since the
        last write, in one atomic update; a simulated trial also keeps the simulator's truth at its
        samples (TRUTH_DATASETS, evaluation only, as float32). The samples are stored losslessly: read
        back, they are the values given."""
        missing = set(TRIAL_DATASETS) - set(arrays)
        if missing:
            raise ValueError(f"trial arrays lack {sorted(missing)}")

        def write(f: h5py.File) -> None:
            trials = f.require_group("trials")
            g = trials.create_group(f"{attempt:02d}")
            for name, unit in TRIAL_DATASETS.items():
                if name not in SHARED_TRIAL_DATASETS:
                    _dataset(g, name, arrays[name], unit)
                    continue
                digest = _content_sha256(arrays[name])
                if not _link_same(trials, g, name, digest):
                    _dataset(g, name, arrays[name], unit).attrs["content_sha256"] = digest
            if truth:
                hidden = g.create_group("truth")
                for name, values in truth.items():
                    # float32: the simulator's state for evaluation (7 significant digits, far finer
                    # than anything judged by it), at a third of float64's compressed size
                    _dataset(hidden, name, np.asarray(values, dtype=np.float32), TRUTH_DATASETS[name])
            g.attrs.update({k: v for k, v in vars(info).items() if k != "number"})
            _append_events(f, events)

        self._atomic(write)

    def add_events(self, events: list[Event]) -> None:
        """Append (time, kind, detail) events (safety and operator events)."""
        if events:
            self._atomic(lambda f: _append_events(f, events))

    # ------------------------------------------------------------------ the atomic update
    def _remove_stale_copies(self) -> None:
        """A process killed in the middle of an update leaves its working copy behind; the file itself
        is whole. Remove copies whose writer is gone."""
        for tmp in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            pid = tmp.name[len(self.path.name) + 2 : -len(".tmp")]
            if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
                tmp.unlink(missing_ok=True)

    def _atomic(self, change: Callable[[h5py.File], None], new: bool = False) -> None:
        self._remove_stale_copies()  # a writer tidies up after writers that were killed; readers never do
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            if not new:
                shutil.copyfile(self.path, tmp)
            with h5py.File(tmp, "w" if new else "r+") as f:
                change(f)
                f.flush()
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
            fsync_folder(self.path.parent)
        except OSError as exc:
            raise SessionError(
                f"could not write {self.path}: {exc}",
                hint="free disk space or fix permissions; the last complete file is kept",
            ) from exc
        finally:
            if tmp.exists():
                tmp.unlink()


def fsync_folder(folder: Path) -> None:
    """Make a rename or an unlink in ``folder`` durable (its directory entry on disk)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _step(f: h5py.File, step: str) -> h5py.Group:
    if step not in _steps_done(f):
        raise SessionError(
            f"the {step} step is not in the session file",
            hint=f"run it: fesexo calibrate --step {step}",
        )
    return f[_STEP_GROUPS[step]]


def _known(names: tuple[str, ...], datasets: dict[str, str], what: str) -> None:
    """Refuse a dataset name that is not one of ``datasets`` (a typo would read as nothing)."""
    unknown = set(names) - set(datasets)
    if unknown:
        raise ValueError(f"no {what} dataset {sorted(unknown)[0]!r}; known: {', '.join(datasets)}")


def _trial_info(name: str, g: h5py.Group) -> TrialInfo:
    a = g.attrs
    return TrialInfo(
        number=name,
        condition=_text(a["condition"]),
        status=_text(a["status"]),
        schedule_index=int(a["schedule_index"]),
        detail=_text(a.get("detail", "")),
        rms_error_deg=float(a.get("rms_error_deg", float("nan"))),
        mean_sq_tau_exo_nm2=float(a.get("mean_sq_tau_exo_nm2", float("nan"))),
        deadline_misses=int(a.get("deadline_misses", 0)),
        wall_s=float(a.get("wall_s", float("nan"))),
        finished=_text(a.get("finished", "")),
        wire_trace=_text(a.get("wire_trace", "")),
    )


def _append_events(f: h5py.File, events: list[Event]) -> None:
    if not events:
        return
    group = f["events"]
    n = group["time"].shape[0]
    for name, column in zip(("time", "kind", "detail"), zip(*events, strict=True), strict=True):
        ds = group[name]
        ds.resize((n + len(events),))
        ds[n:] = list(column)


def _text(value: Any) -> str:
    """A stored string as str, whichever way h5py hands it over (bytes from datasets, str from attrs)."""
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)
