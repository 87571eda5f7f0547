"""BOP results CSV (bop19): ``scene_id,im_id,obj_id,score,R,t,time``.

R: 9 numbers row-major separated by spaces; t: 3 numbers in millimetres; time: seconds per image
(-1 if unknown). ``PoseResult`` holds metres.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dclpose.core.fileio import atomic_write_text
from dclpose.core.units import MM_PER_M  # noqa: F401 (also re-exported here)

__all__ = ["HEADER", "PoseResult", "format_row", "write_results_csv", "read_results_csv", "ResultsWriter"]

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass(frozen=True, eq=False)
class PoseResult:
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray  # (3, 3)
    t_m: np.ndarray  # (3,) metres
    time_s: float = -1.0  # -1: unknown


def _num(x: float) -> str:
    x = float(x)
    if not np.isfinite(x):
        raise ValueError(f"non-finite value {x} in a BOP result")
    return repr(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


def format_row(r: PoseResult) -> str:
    R = np.asarray(r.R, np.float64).reshape(-1)
    t_mm = np.asarray(r.t_m, np.float64).reshape(-1) * MM_PER_M
    if R.size != 9 or t_mm.size != 3:
        raise ValueError(f"result {r.scene_id}/{r.im_id}/{r.obj_id}: R needs 9 values, t 3")
    return ",".join(
        [
            str(int(r.scene_id)),
            str(int(r.im_id)),
            str(int(r.obj_id)),
            _num(r.score),
            " ".join(repr(float(x)) for x in R),
            " ".join(repr(round(float(x), 9)) for x in t_mm),
            _num(r.time_s),
        ]
    )


def write_results_csv(path, results) -> None:
    """Writes all results at once (atomic: temp file + os.replace)."""
    lines = [HEADER] + [format_row(r) for r in results]
    atomic_write_text(path, "\n".join(lines) + "\n")


def _parse_row(line: str, where: str) -> PoseResult:
    parts = line.split(",")
    if len(parts) != 7:
        raise ValueError(f"{where}: expected 7 comma-separated fields, got {len(parts)}")
    try:
        scene_id, im_id, obj_id = int(parts[0]), int(parts[1]), int(parts[2])
        score = float(parts[3])
        R = np.array([float(x) for x in parts[4].split()], np.float64)
        t = np.array([float(x) for x in parts[5].split()], np.float64)
        time_s = float(parts[6])
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    if R.size != 9:
        raise ValueError(f"{where}: R must have 9 values, got {R.size}")
    if t.size != 3:
        raise ValueError(f"{where}: t must have 3 values, got {t.size}")
    return PoseResult(scene_id, im_id, obj_id, score, R.reshape(3, 3), t / MM_PER_M, time_s)


def read_results_csv(path) -> list[PoseResult]:
    """Reads a results CSV; the header must be exactly ``HEADER``. Errors give line numbers."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"results file not found: {path}") from None
    lines = text.splitlines()
    if not lines or lines[0].strip("\ufeff") != HEADER:
        got = lines[0] if lines else "<empty file>"
        raise ValueError(f"{path}:1: header must be exactly {HEADER!r}, got {got!r}")
    out = []
    for no, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        out.append(_parse_row(line, f"{path}:{no}"))
    return out


class ResultsWriter:
    """Appends results one row at a time, flushing each row, so a killed run can resume.

    Opening an existing file checks its header and drops a trailing partial row (a line without
    its newline, left by a crash); ``existing`` holds the results already in the file.
    ``fsync=True`` also forces every row to disk (slower).
    """

    def __init__(self, path, fsync: bool = False):
        self.path = Path(path)
        self.fsync = fsync
        self.existing: list[PoseResult] = []
        if self.path.is_file() and self.path.stat().st_size > 0:
            data = self.path.read_bytes()
            if not data.endswith(b"\n"):
                cut = data.rfind(b"\n") + 1
                with open(self.path, "r+b") as f:
                    f.truncate(cut)
            if self.path.stat().st_size == 0:
                self._f = open(self.path, "a", encoding="utf-8", newline="\n")
                self._write_line(HEADER)
                return
            self.existing = read_results_csv(self.path)
            self._f = open(self.path, "a", encoding="utf-8", newline="\n")
        else:
            self._f = open(self.path, "w", encoding="utf-8", newline="\n")
            self._write_line(HEADER)

    def done_images(self) -> set[tuple[int, int]]:
        """(scene_id, im_id) pairs with at least one result already written."""
        return {(r.scene_id, r.im_id) for r in self.existing}

    def _write_line(self, line: str) -> None:
        self._f.write(line + "\n")
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def write(self, result: PoseResult) -> None:
        self._write_line(format_row(result))

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> ResultsWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
