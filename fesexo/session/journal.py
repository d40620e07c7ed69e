"""The journal of the trial in progress: its samples on disk within a fraction of a second, so a
trial that never reaches the session file (its process killed or crashed, the power lost, the
file's write failed) still leaves a marked record. The session file is only ever replaced whole
(its atomic update), once a trial ends; the journal is what lies between two such updates.

Two files beside the session file, named after it:

- ``.<name>.trial.json``: the header, written once when the trial begins (written whole and renamed,
  so it is either there complete or not at all): who and what the trial is, and its columns with
  their dtypes;
- ``.<name>.trial.f64``: the samples, appended by a thread of the journal's own (never the control
  loop: it only says how far it has recorded) as rows of float64 little-endian, one value per
  column, and fsync'ed after each append. A process killed mid-append leaves a torn last row;
  reading keeps the whole rows only.

Float64 holds every value of a trial's columns exactly (their floats, and the small integers of its
phases and flags), so a recovered sample is the sample recorded. The format is this simple on
purpose: HDF5, which the session file uses, is not safe to append to while the process may die.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fesexo.errors import SessionError
from fesexo.session.store import fsync_folder

FLUSH_PERIOD_S = 0.25  # how often the journal's thread appends what the loop has recorded since
FORMAT = "fesexo-trial-journal/1"
ROW_DTYPE = np.dtype("<f8")

Rows = Callable[[int, int], dict[str, np.ndarray]]  # (start, stop) -> each column's samples in it
Progress = Callable[[], int]  # how many samples are recorded (and will not change) so far


def journal_paths(session_path: Path) -> tuple[Path, Path]:
    """(header, samples) of the journal beside a session file."""
    p = Path(session_path)
    return p.with_name(f".{p.name}.trial.json"), p.with_name(f".{p.name}.trial.f64")


@dataclass(frozen=True)
class JournalColumn:
    name: str
    dtype: str  # numpy's dtype string of the column as the trial holds it ("<f8", "|i1", ...)


@dataclass
class RecoveredTrial:
    """What a journal left by a process that died during its trial holds."""

    header: dict[str, Any]  # the trial's own fields (attempt, slot, condition, ...), as it began
    columns: dict[str, np.ndarray]  # each column's recorded samples, in its own dtype
    samples: int


class TrialJournal:
    """The journal of one trial: ``begin`` writes its header, then its thread appends the rows
    ``rows(start, stop)`` gives up to ``progress()`` every FLUSH_PERIOD_S until ``end``; ``discard``
    removes it once the session file holds the trial."""

    def __init__(
        self,
        session_path: Path,
        header: dict[str, Any],
        columns: list[JournalColumn],
        rows: Rows,
        progress: Progress,
    ) -> None:
        self.session_path = Path(session_path)
        self.header_path, self.samples_path = journal_paths(session_path)
        self.header = header
        self.columns = columns
        self._rows, self._progress = rows, progress
        self.written = 0  # samples on disk
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._keep, name="fesexo-trial-journal", daemon=True)
        self._file: Any = None
        self.error: BaseException | None = None  # what stopped the thread's appends, if anything
        self.begun = False  # its header is on disk: the journal is this trial's

    def begin(self) -> None:
        """The header on disk (whole, or not at all), an empty samples file, and the thread started."""
        existing = [p for p in (self.header_path, self.samples_path) if p.exists()]
        if existing:  # the workflow keeps a dead process's journal before it begins another
            raise SessionError(
                f"{existing[0].name} holds a trial that is not in the session file yet",
                hint="run fesexo run again: it keeps that trial as aborted first",
            )
        document = {
            "format": FORMAT,
            "trial": self.header,
            "columns": [{"name": c.name, "dtype": c.dtype} for c in self.columns],
        }
        tmp = self.header_path.with_name(self.header_path.name + f".{os.getpid()}.tmp")
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(document, fh)
                fh.flush()
                os.fsync(fh.fileno())
            self._file = open(self.samples_path, "wb")  # noqa: SIM115 (kept open by the thread)
            os.replace(tmp, self.header_path)
            self.begun = True
            fsync_folder(self.header_path.parent)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            if self._file is not None and not self.begun:  # samples without a header: no trial
                self._file.close()
                self._file = None
                self.samples_path.unlink(missing_ok=True)
            raise SessionError(
                f"cannot begin the trial journal {self.header_path.name}: {exc}",
                hint="free disk space or fix the sessions folder's permissions",
            ) from exc
        self._thread.start()

    def _append(self, through: int | None = None) -> None:
        done = self._progress() if through is None else through
        if done <= self.written:
            return
        rows = self._rows(self.written, done)
        block = np.empty((done - self.written, len(self.columns)), dtype=ROW_DTYPE)
        for i, c in enumerate(self.columns):
            block[:, i] = rows[c.name]
        self._file.write(block.tobytes())
        self._file.flush()
        os.fsync(self._file.fileno())
        self.written = done

    def _keep(self) -> None:
        try:
            while not self._stop.wait(FLUSH_PERIOD_S):
                self._append()
        except Exception as exc:  # kept for end(), which hands it to the workflow to say
            self.error = exc

    def end(self, through: int | None = None) -> BaseException | None:
        """Stop the thread (after appending the rows up to ``through``, a trial that has run to its
        end) and close the samples file; the journal stays on disk until ``discard`` (the session
        file holds the trial by then). Returns what made an append fail, if one did: the trial itself
        goes on and is kept (the journal only stands in for it if it never reaches the session file).
        A journal ended once ends again at once, returning None (its failure was handed on already)."""
        if self._stop.is_set():
            return None
        self._stop.set()
        if self._thread.ident is not None:
            self._thread.join()
        if through is not None and self.error is None and self._file is not None:
            try:
                self._append(through)
            except Exception as exc:  # handed to the workflow to say, as the thread's are
                self.error = exc
        if self._file is not None:
            try:
                self._file.close()
            except OSError as exc:
                self.error = self.error or exc
            self._file = None
        return self.error

    def discard(self) -> None:
        discard_journal(self.session_path)


def discard_journal(session_path: Path) -> None:
    """Remove the journal beside a session file (the session holds its trial now)."""
    header, samples = journal_paths(session_path)
    try:
        header.unlink(missing_ok=True)  # the header first: without it the samples are no trial
        samples.unlink(missing_ok=True)
        fsync_folder(header.parent)
    except OSError as exc:
        raise SessionError(
            f"cannot remove the trial journal {header.name} (its trial is in the session file): {exc}",
            hint=f"fix the permissions of {header.parent}, or remove {header.name} and {samples.name}",
        ) from exc


def remove_unfinished_headers(session_path: Path) -> None:
    """Remove what a process killed while it began or discarded a trial left: header copies never
    renamed into place, and samples without a header (no trial either way). Only the session's
    recorder may: a live one may be beginning its own (its samples file opens before its header)."""
    header, samples = journal_paths(session_path)
    for copy in header.parent.glob(f"{header.name}.*.tmp"):
        copy.unlink(missing_ok=True)
    if not header.exists():
        samples.unlink(missing_ok=True)


def set_aside_hint(session_path: Path) -> str:
    """How to go on past a journal that cannot be read (keeping it for whoever looks into it)."""
    header, samples = journal_paths(session_path)
    return f"move {header.name} and {samples.name} out of {header.parent} to go on without that trial"


def read_journal(session_path: Path) -> RecoveredTrial | None:
    """The trial a journal beside the session file holds (None: there is none). Its whole rows are
    kept, a torn last row is not; samples without a header are no trial. It only reads: readers
    (`fesexo session show`) call it beside a live recorder."""
    header_path, samples_path = journal_paths(session_path)
    if not header_path.exists():
        return None
    fix = set_aside_hint(session_path)
    try:
        document = json.loads(header_path.read_text(encoding="utf-8"))
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} header")
        trial = dict(document["trial"])
        columns = [JournalColumn(str(c["name"]), str(c["dtype"])) for c in document["columns"]]
        dtypes = [np.dtype(c.dtype) for c in columns]
        if not columns:
            raise ValueError("no columns")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise SessionError(f"{header_path.name} is not a readable trial journal: {exc}", hint=fix) from exc
    try:
        raw = samples_path.read_bytes() if samples_path.exists() else b""
    except OSError as exc:
        raise SessionError(f"cannot read {samples_path.name}: {exc}", hint=fix) from exc
    width = ROW_DTYPE.itemsize * len(columns)
    samples = len(raw) // width
    block = np.frombuffer(raw[: samples * width], dtype=ROW_DTYPE).reshape(samples, len(columns))
    values = {c.name: block[:, i].astype(dt) for i, (c, dt) in enumerate(zip(columns, dtypes, strict=True))}
    return RecoveredTrial(trial, values, samples)
