"""Where a report's figures go, checked before any work (a study's and a report's first step): light
on purpose, so a study's parent checks it without loading the report's plotting and statistics."""

from __future__ import annotations

import json
import os
from pathlib import Path

from fesexo.errors import ConfigError
from fesexo.session.store import writable_folder

FIGURES_MANIFEST = "report-sources.json"  # which sessions folder(s) a figures folder belongs to


def sources_of(sources: Path | list[Path]) -> list[str]:
    """The sessions folders a report reads: a folder itself, or the folders of its session files."""
    folders = [sources] if isinstance(sources, Path) else [p.parent for p in sources]
    return sorted({str(Path(f).resolve()) for f in folders})


def report_folder(sources: Path | list[Path], out: Path | None) -> Path:
    """Where a report's figures go: ``--out``, or a ``report`` folder beside the sessions it reports.
    Checked before any work: a folder (or creatable), writable, and not holding the figures of the
    sessions of another study (those are never overwritten silently)."""
    folders = sources_of(sources)
    folder = Path(out) if out is not None else Path(os.path.commonpath(folders)) / "report"
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"--out {folder} is a file, not a folder", hint="give a folder for the figures")
    writable_folder(folder, "figures", "--out")
    manifest = folder / FIGURES_MANIFEST
    if manifest.is_file():
        try:
            owners = list(json.loads(manifest.read_text(encoding="utf-8"))["sessions_folders"])
        except (ValueError, KeyError, TypeError):
            owners = []
        if owners != folders:
            raise ConfigError(
                f"{folder} holds the figures of the sessions in {', '.join(owners) or 'another study'}",
                hint="give another --out (or remove those figures first)",
            )
    elif folder.is_dir() and any(folder.glob("*.png")):
        raise ConfigError(
            f"{folder} already holds figures that are not this report's",
            hint="give another --out (or remove those figures first)",
        )
    return folder
