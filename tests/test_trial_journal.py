"""The journal of the trial in progress: what a process that dies during a trial leaves of it."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fesexo.errors import SessionError
from fesexo.session.journal import (
    FLUSH_PERIOD_S,
    JournalColumn,
    TrialJournal,
    discard_journal,
    journal_paths,
    read_journal,
    remove_unfinished_headers,
)

COLUMNS = [JournalColumn("t", "<f8"), JournalColumn("theta", "<f8"), JournalColumn("flags", "|i1")]
N = 1000


def _trial() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    return {
        "t": np.arange(N) * 1e-3,
        "theta": rng.normal(0.0, 0.5, N),  # every bit of a float64 must come back
        "flags": rng.integers(0, 8, N).astype(np.int8),
    }


def _journal(folder: Path, values: dict[str, np.ndarray], recorded: list[int]) -> TrialJournal:
    """A journal of ``values`` whose loop has recorded ``recorded[0]`` samples so far."""
    return TrialJournal(
        folder / "S01.h5",
        {"attempt": 3, "slot": 7, "condition": "pd"},
        COLUMNS,
        lambda a, b: {name: v[a:b] for name, v in values.items()},
        lambda: recorded[0],
    )


def _until_written(journal: TrialJournal, samples: int) -> None:
    deadline = time.monotonic() + 20 * FLUSH_PERIOD_S + 5.0
    while journal.written < samples:
        assert time.monotonic() < deadline, f"the journal's thread wrote {journal.written} of {samples}"
        time.sleep(FLUSH_PERIOD_S / 5)


def test_a_trial_journal_keeps_the_recorded_samples_bit_for_bit_as_the_loop_goes(tmp_path: Path) -> None:
    values, recorded = _trial(), [0]
    journal = _journal(tmp_path, values, recorded)
    journal.begin()
    assert read_journal(tmp_path / "S01.h5").samples == 0  # begun: the header alone is a trial
    for done in (250, 600, 999):
        recorded[0] = done
        _until_written(journal, done)
        kept = read_journal(tmp_path / "S01.h5")
        assert kept is not None and kept.samples == done
        assert kept.header == {"attempt": 3, "slot": 7, "condition": "pd"}
        for name, v in values.items():
            assert kept.columns[name].dtype == v.dtype
            np.testing.assert_array_equal(kept.columns[name], v[:done])
    assert journal.end() is None
    journal.discard()
    assert not any(p.exists() for p in journal_paths(tmp_path / "S01.h5"))
    assert read_journal(tmp_path / "S01.h5") is None


@pytest.fixture(scope="module")
def whole_journal(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, bytes]:
    """The header and samples of a journal that kept all N samples of _trial()."""
    folder = tmp_path_factory.mktemp("whole")
    journal = _journal(folder, _trial(), [N])
    journal.begin()
    _until_written(journal, N)
    journal.end()
    header, samples = journal_paths(folder / "S01.h5")
    return header.read_bytes(), samples.read_bytes()


@settings(max_examples=200, deadline=None)
@given(cut=st.integers(min_value=0, max_value=N * 8 * len(COLUMNS) + 7))
def test_a_journal_cut_at_any_byte_keeps_exactly_its_whole_rows(
    tmp_path_factory: pytest.TempPathFactory, whole_journal: tuple[bytes, bytes], cut: int
) -> None:
    """A process killed mid-append leaves a torn last row: reading keeps the rows before it."""
    folder = tmp_path_factory.mktemp("cut")
    header, samples = journal_paths(folder / "S01.h5")
    header.write_bytes(whole_journal[0])
    samples.write_bytes(whole_journal[1][:cut])
    values = _trial()
    kept = read_journal(folder / "S01.h5")
    assert kept is not None and kept.samples == cut // (8 * len(COLUMNS))
    for name, v in values.items():
        np.testing.assert_array_equal(kept.columns[name], v[: kept.samples])


@settings(max_examples=80, deadline=None)
@given(garbage=st.binary(max_size=300) | st.text(max_size=200).map(str.encode))
@example(b"[]")
@example(b'"fesexo-trial-journal/1"')
@example(b'{"format": "fesexo-trial-journal/1", "trial": 5, "columns": []}')
@example(b'{"format": "fesexo-trial-journal/1", "trial": {}, "columns": [{"name": "t", "dtype": "no"}]}')
@example(b'{"format": "fesexo-trial-journal/1", "trial": {}, "columns": [7]}')
def test_a_garbage_journal_header_is_one_error_that_says_how_to_set_it_aside(
    tmp_path_factory: pytest.TempPathFactory, garbage: bytes
) -> None:
    folder = tmp_path_factory.mktemp("garbage")
    header, _ = journal_paths(folder / "S01.h5")
    header.write_bytes(garbage)
    with pytest.raises(SessionError) as caught:
        read_journal(folder / "S01.h5")
    assert "move" in caught.value.hint and header.name in caught.value.hint
    assert header.exists()  # set aside by the operator, never deleted unread


def test_samples_without_a_header_are_no_trial_and_are_removed(tmp_path: Path) -> None:
    """A process killed as it began a trial (before its header) or as it discarded one (after)."""
    header, samples = journal_paths(tmp_path / "S01.h5")
    samples.write_bytes(b"\0" * 48)
    unfinished = header.with_name(header.name + ".4242.tmp")  # its header's copy, never renamed
    unfinished.write_text("{")
    assert read_journal(tmp_path / "S01.h5") is None
    assert samples.exists()  # a reader leaves them: a live recorder may be beginning its trial
    remove_unfinished_headers(tmp_path / "S01.h5")  # the recorder's own cleanup
    assert not samples.exists()
    assert not unfinished.exists() and not list(tmp_path.iterdir())


def test_a_journal_is_not_begun_over_another_trials(tmp_path: Path) -> None:
    first = _journal(tmp_path, _trial(), [10])
    first.begin()
    first.end()
    with pytest.raises(SessionError, match="not in the session file yet"):
        _journal(tmp_path, _trial(), [0]).begin()
    discard_journal(tmp_path / "S01.h5")
    second = _journal(tmp_path, _trial(), [0])
    second.begin()
    assert second.end() is None


def test_a_journal_that_cannot_append_says_why_and_the_trial_goes_on(tmp_path: Path) -> None:
    """The journal only stands in for the trial if the process dies: its failure is handed to the
    workflow to say, not raised into the trial."""
    values, recorded = _trial(), [0]
    journal = TrialJournal(
        tmp_path / "S01.h5",
        {"attempt": 1, "slot": 0, "condition": "pd"},
        COLUMNS,
        lambda a, b: {"t": values["t"][a:b]},  # a column short: the append fails
        lambda: recorded[0],
    )
    journal.begin()
    recorded[0] = 100
    deadline = time.monotonic() + 5.0
    while journal.error is None and time.monotonic() < deadline:
        time.sleep(FLUSH_PERIOD_S / 5)
    error = journal.end()
    assert isinstance(error, KeyError)
