"""The batch outputs, safe to kill at any moment: a JSONL journal and the BOP results CSV derived from it.

Design (why a kill leaves both files valid, and why a rerun neither redoes nor duplicates):

- The JSONL is the journal and the only source of truth: one line per completed image, holding
  everything the service returned *and* the exact CSV lines of that image (``csv_rows``). The
  CSV is a pure function of the journal: its header followed by every record's ``csv_rows``, in
  journal order.
- Per completed image (one writer thread): append the JSONL line, flush, fsync; then append its
  CSV rows, flush, fsync. The CSV never runs ahead of the journal.
- A kill can therefore leave (a) a half-written last JSONL line, (b) a JSONL line whose CSV rows
  are missing or half-written. On start, ``ResultJournal`` truncates (a) — that image was not
  complete and is done again — and repairs (b) from the journal without a request: if the CSV
  on disk is a prefix of the CSV the journal implies (the only state a crash can leave), the
  missing suffix is appended (completing a half-written row). Anything else (a CSV from another
  run, or edited) is refused, unless ``rebuild_csv`` asks to replace it by the journal's CSV
  atomically (temp file, fsync, rename). Afterwards every
  journaled image is complete in BOTH files and is skipped; nothing else is.
- Images that failed with a transient error (connection, timeout, 429/503 after the retries) are
  not journaled, so a rerun retries them. Answers with a permanent error (e.g. 422) are journaled
  with ``status: "error"`` and not retried.
- An exclusive ``flock`` on the journal refuses a second batch process on the same outputs.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
from pathlib import Path

from dclpose.core.bop.results import HEADER
from dclpose.core.fileio import atomic_write_text

log = logging.getLogger("dclpose.clients.journal")

Key = tuple[int, int]  # (scene_id, im_id)


class JournalError(RuntimeError):
    """The outputs cannot be resumed safely (corrupt journal, or another run holds them)."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_journal(path: Path, truncate: bool = False) -> list[dict]:
    """Returns the complete records of a journal; a half-written last line is dropped (and, with
    ``truncate``, cut from the file). A bad line that is not the last one raises JournalError."""
    path = Path(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    records: list[dict] = []
    pos = 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        line = data[pos:] if end < 0 else data[pos:end]
        try:
            if end < 0:
                raise ValueError("no newline")
            rec = json.loads(line)
            if not isinstance(rec, dict) or not {"scene_id", "im_id", "csv_rows"} <= rec.keys():
                raise ValueError("not a journal record")
        except ValueError as err:
            if end >= 0 and data[end + 1 :].strip():
                raise JournalError(
                    f"{path}: line {len(records) + 1} is corrupt ({err}) and is not the last line; refusing to resume"
                ) from None
            if truncate:
                with open(path, "r+b") as f:
                    f.truncate(pos)
                    f.flush()
                    os.fsync(f.fileno())
                log.warning("%s: dropped a half-written last line (%d bytes)", path, len(data) - pos)
            break
        records.append(rec)
        pos = end + 1
    return records


class ResultJournal:
    """Opens (creating or resuming) the JSONL journal and the CSV; ``append`` records one image.

    ``done``: (scene_id, im_id) -> the journal record of every image already complete.
    """

    def __init__(self, jsonl_path, csv_path, fsync: bool = True, rebuild_csv: bool = False):
        self.jsonl_path, self.csv_path, self.fsync = Path(jsonl_path), Path(csv_path), fsync
        for p in (self.jsonl_path, self.csv_path):
            p.parent.mkdir(parents=True, exist_ok=True)
        self._jf = open(self.jsonl_path, "ab")
        try:
            fcntl.flock(self._jf.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._jf.close()
            raise JournalError(f"{self.jsonl_path} is in use by another batch run") from None
        try:
            records = read_journal(self.jsonl_path, truncate=True)
            self.done: dict[Key, dict] = {}
            for rec in records:
                key = (int(rec["scene_id"]), int(rec["im_id"]))
                if key in self.done:
                    raise JournalError(f"{self.jsonl_path}: image {key} appears twice; refusing to resume")
                self.done[key] = rec
            self.repaired = self._repair_csv(records, rebuild_csv)
            self._cf = open(self.csv_path, "ab")
        except BaseException:
            self._jf.close()
            raise
        _fsync_dir(self.jsonl_path.parent)

    def _repair_csv(self, records: list[dict], rebuild: bool) -> str:
        """Makes the CSV equal to the journal's; returns what was done ('', 'appended' or 'rewritten')."""
        expected = "\n".join([HEADER] + [row for r in records for row in r["csv_rows"]]) + "\n"
        want = expected.encode("utf-8")
        have = self.csv_path.read_bytes() if self.csv_path.is_file() else b""
        if have == want:
            return ""
        if want.startswith(have):  # the state a crash leaves: rows missing or half-written at the end
            with open(self.csv_path, "ab") as f:
                f.write(want[len(have) :])
                f.flush()
                os.fsync(f.fileno())
            if have:
                log.warning("%s: completed %d bytes of CSV rows from the journal", self.csv_path, len(want) - len(have))
            return "appended" if have else ""
        if not rebuild:
            raise JournalError(
                f"{self.csv_path} does not match the journal {self.jsonl_path} (not a state a "
                f"crash leaves: another run's CSV?); pass the matching journal, remove the CSV, "
                f"or rebuild it from the journal"
            )
        log.warning(
            "%s does not match the journal %s; rewriting it from the journal (%d images)",
            self.csv_path,
            self.jsonl_path,
            len(records),
        )
        atomic_write_text(self.csv_path, expected)
        return "rewritten"

    def append(self, record: dict, csv_rows: list[str]) -> None:
        """Journals one completed image, then writes its CSV rows (each file flushed and fsynced)."""
        key = (int(record["scene_id"]), int(record["im_id"]))
        if key in self.done:
            raise JournalError(f"image {key} is already in the journal")
        if any("\n" in r for r in csv_rows):
            raise ValueError("a CSV row must not contain a newline")
        record = {**record, "csv_rows": list(csv_rows)}
        self._write(self._jf, (json.dumps(record, separators=(",", ":")) + "\n").encode("utf-8"))
        if csv_rows:
            self._write(self._cf, ("\n".join(csv_rows) + "\n").encode("utf-8"))
        self.done[key] = record

    def _write(self, f, data: bytes) -> None:
        f.write(data)
        f.flush()
        if self.fsync:
            os.fsync(f.fileno())

    def close(self) -> None:
        for f in (getattr(self, "_cf", None), self._jf):
            if f is not None and not f.closed:
                f.close()

    def __enter__(self) -> ResultJournal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
