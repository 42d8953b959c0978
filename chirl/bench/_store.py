"""The results file of a sweep: ``DIR/results.csv``, one row per completed cell, resumable.

Durability: a row is written only when its cell has completed, as one ``write`` of one whole
line followed by ``flush`` and ``os.fsync``, by the one process that drives the sweep (workers
only compute). A kill can therefore leave at most a partial *last* line, with no newline at its
end; :meth:`ResultStore.repair` truncates it away before a resumed sweep appends, and the cell
it belonged to runs again. Any other malformed line is corruption and raises
:class:`~chirl.bench.BenchError` rather than being dropped silently: a header other than
:data:`COLUMNS`, a row of another width, a field of the wrong type (an integer column that
does not hold a non-negative integer, a float column that does not parse, ``options`` that
is not a JSON object, an empty ``method`` or ``domain``), bytes that are not UTF-8, or a line
the CSV reader cannot parse. The message names the file and the line.

A lock (``fcntl.flock`` on ``DIR/.results.lock``) keeps two sweeps from appending to one
directory at the same time.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from chirl.bench._cells import BenchError, CellOutcome

__all__ = ["COLUMNS", "KEY_COLUMNS", "ResultStore", "typed_row"]

logger = logging.getLogger(__name__)

COLUMNS: tuple[str, ...] = (
    "method",
    "domain",
    "size",
    "trajectories",
    "repeat",
    "seed",
    "epochs",
    "evd",
    "evd_normalized",
    "evd_random",
    "evd_fraction",
    "nll",
    "heldout_nll",
    "seconds_per_epoch",
    "seconds",
    "success_rate",
    "options",
    "hmdp_version",
    "chirl_version",
    "torch_version",
    "numpy_version",
    "host",
    "timestamp",
)
"""Columns of ``results.csv``, in order."""

KEY_COLUMNS: tuple[str, ...] = ("domain", "size", "method", "trajectories", "repeat", "epochs", "options")
"""Columns that identify a cell (:attr:`chirl.bench.Cell.key`, in this order)."""


_INT_COLUMNS: tuple[str, ...] = ("trajectories", "repeat", "seed", "epochs")
_OPTIONAL_INT_COLUMNS: tuple[str, ...] = ("size",)  # empty: the domain's default
_FLOAT_COLUMNS: tuple[str, ...] = (
    "evd",
    "evd_normalized",
    "evd_random",
    "evd_fraction",
    "nll",
    "heldout_nll",
    "seconds_per_epoch",
    "seconds",
    "success_rate",
)
_NONEMPTY_COLUMNS: tuple[str, ...] = ("method", "domain")
_INT = re.compile(r"[0-9]+")


def _bad_field(row: dict[str, str]) -> str | None:
    """Describe the first field of ``row`` that has the wrong type; None when every field is fine."""
    for c in _NONEMPTY_COLUMNS:
        if not row[c]:
            return f"column {c!r} is empty"
    for c in (*_INT_COLUMNS, *_OPTIONAL_INT_COLUMNS):
        v = row[c]
        if not (_INT.fullmatch(v) or (c in _OPTIONAL_INT_COLUMNS and v == "")):
            want = "a non-negative integer" + (" or empty" if c in _OPTIONAL_INT_COLUMNS else "")
            return f"column {c!r} must be {want}; got {v!r}"
    for c in _FLOAT_COLUMNS:
        v = row[c]
        if v == "":
            continue  # written by no version of append, read as NaN by chirl.plots
        try:
            float(v)
        except ValueError:
            return f"column {c!r} must be a number (or nan); got {v!r}"
    try:
        opts = json.loads(row["options"])
    except json.JSONDecodeError:
        opts = None
    if not isinstance(opts, dict):
        return f"column 'options' must be a JSON object; got {row['options']!r}"
    return None


def typed_row(row: Mapping[str, str]) -> dict[str, Any]:
    """Return a validated row with typed fields.

    Int columns become int, float columns float (blank: NaN), ``size`` int or None (blank: the
    domain's default grid); the rest stay strings.
    """
    out: dict[str, Any] = dict(row)
    for c in _INT_COLUMNS:
        out[c] = int(row[c])
    for c in _OPTIONAL_INT_COLUMNS:
        out[c] = int(row[c]) if row[c] else None
    for c in _FLOAT_COLUMNS:
        out[c] = float(row[c]) if row[c] else math.nan
    return out


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-trip form; "nan" for NaN


class ResultStore:
    """Append-only CSV of completed cells in ``directory/results.csv``.

    Parameters
    ----------
    directory : path
        The sweep directory (created when missing).
    """

    FILENAME = "results.csv"

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        self.path = self.directory / self.FILENAME
        self._header = ",".join(COLUMNS) + "\n"

    # ---- reading ---------------------------------------------------------------------------
    def repair(self) -> int:
        """Drop a partial last line left by a kill; returns the number of bytes removed.

        Also writes the header into a missing or empty file (or one holding only a partial header).
        """
        self.directory.mkdir(parents=True, exist_ok=True)
        if not self.path.exists():
            self._write_header()
            return 0
        with open(self.path, "rb+") as f:
            data = f.read()
            cut = data.rfind(b"\n") + 1
            dropped = len(data) - cut
            if dropped:
                logger.warning(
                    "%s: dropping a partial last line of %d bytes (a sweep was killed mid-write): %r",
                    self.path,
                    dropped,
                    data[cut : cut + 80],
                )
                f.truncate(cut)
                f.flush()
                os.fsync(f.fileno())
        if cut == 0:
            self._write_header()
        return dropped

    def _write_header(self) -> None:
        with open(self.path, "w", newline="") as f:
            f.write(self._header)
            f.flush()
            os.fsync(f.fileno())

    def rows(self) -> list[dict[str, str]]:
        """All complete rows (strings), in file order; a partial last line is ignored, not removed."""
        if not self.path.exists():
            return []
        return self.read(self.path)

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> list[dict[str, str]]:
        """Return the validated rows (strings) of the results file at ``path``, less a partial last line."""
        data = Path(path).read_bytes()
        return cls.parse(data[: data.rfind(b"\n") + 1], source=os.fspath(path))

    @staticmethod
    def parse(text: str | bytes, *, source: str = "results.csv") -> list[dict[str, str]]:
        """Rows of a results file's text or bytes (without a partial last line), validated.

        Checks the header, each row's width and each field's type (see the module docstring);
        bytes must be UTF-8. Raises :class:`~chirl.bench.BenchError` naming ``source`` and the line.
        """
        if isinstance(text, bytes):
            raw = text
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                line = raw[: exc.start].count(b"\n") + 1
                raise BenchError(
                    f"{source}, line {line}: not UTF-8 text (byte {raw[exc.start : exc.start + 1]!r} "
                    f"at offset {exc.start}); the file is corrupt"
                ) from None
        if not text:
            return []
        reader = csv.reader(io.StringIO(text, newline=""), strict=True)
        try:
            header = next(reader, None)
            if header is None:
                return []
            if tuple(header) != COLUMNS:
                raise BenchError(
                    f"{source}: header {header!r} is not this harness's columns {list(COLUMNS)!r}; "
                    "write the sweep to a fresh directory"
                )
            rows = []
            for rec in reader:
                line = reader.line_num
                if len(rec) != len(COLUMNS):
                    raise BenchError(
                        f"{source}, line {line}: {len(rec)} fields, expected {len(COLUMNS)}: {rec!r}"
                    )
                row = dict(zip(COLUMNS, rec, strict=True))
                bad = _bad_field(row)
                if bad is not None:
                    raise BenchError(f"{source}, line {line}: {bad}")
                rows.append(row)
        except csv.Error as exc:
            raise BenchError(f"{source}, line {reader.line_num}: unreadable CSV: {exc}") from None
        return rows

    def done(self) -> set[tuple[str, ...]]:
        """Keys (:attr:`Cell.key`) of the cells with a row."""
        keys: set[tuple[str, ...]] = set()
        dup = 0
        for row in self.rows():
            k = tuple(row[c] for c in KEY_COLUMNS)
            dup += k in keys
            keys.add(k)
        if dup:
            logger.warning("%s: %d duplicate cell row(s); the first of each counts", self.path, dup)
        return keys

    # ---- writing ---------------------------------------------------------------------------
    def append(self, outcome: CellOutcome) -> None:
        """Append the row of a completed cell: one write of one line, flush, fsync."""
        if outcome.result is None:
            raise BenchError(f"cell {outcome.cell.label()} failed: it has no row")
        c, r, v = outcome.cell, outcome.result, outcome.versions
        values: Sequence[str] = (
            c.method,
            c.domain,
            "" if c.size is None else str(c.size),
            str(c.trajectories),
            str(c.repeat),
            str(c.seed),
            str(r.epochs),
            _fmt(r.evd),
            _fmt(r.evd_normalized),
            _fmt(r.evd_random),
            _fmt(r.evd_fraction),
            _fmt(r.nll),
            _fmt(r.heldout_nll),
            _fmt(r.seconds_per_epoch),
            _fmt(outcome.seconds),
            _fmt(r.success_rate),
            c.options_json,
            v.get("hmdp", ""),
            v.get("chirl", ""),
            v.get("torch", ""),
            v.get("numpy", ""),
            outcome.host,
            outcome.finished,
        )
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        line = buf.getvalue()
        if line.count("\n") != 1:
            raise BenchError(f"cell {c.label()}: a field holds a newline; refusing to write {line!r}")
        with open(self.path, "a", newline="") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    @contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the directory's sweep lock; raises :class:`BenchError` when another sweep holds it."""
        self.directory.mkdir(parents=True, exist_ok=True)
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            yield
            return
        with open(self.directory / ".results.lock", "a") as lf:
            try:
                fcntl.flock(lf.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError as exc:
                raise BenchError(f"another sweep is writing {os.fspath(self.directory)!r}") from exc
            try:
                yield
            finally:
                fcntl.flock(lf.fileno(), fcntl.LOCK_UN)
