"""Strict parsing shared by the readers: bytes -> numbered rows -> checked numeric columns.

Every problem raises `DataFormatError` with the file, the 1-based line number an editor
shows, and the column name. Checks run in this order, so a file with several problems
reports the first kind found: text encoding, field counts per line, values (the earliest
bad line over all columns), duplicate (time, agent) rows, roles, and the total row count.
Blank lines are skipped but still counted, so line numbers stay those of the file.
"""

from __future__ import annotations

import codecs
import csv
import gc
import io
import math
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from immp_core import OBS_STEPS, PRED_STEPS
from immp_core.errors import DataFormatError

# A recording shorter than one observed + predicted window cannot give a single sample.
MIN_ROWS = OBS_STEPS + PRED_STEPS

# Integers written with a decimal point ("17.0") go through float64, exact only below 2^53.
_EXACT_FLOAT_INTEGER = 2.0**53

Kind = Literal["int", "float", "label"]
TextKind = Kind | Literal["text"]
# Longer text fields are cut to this many characters by the quick parser: no text value
# it is asked for (a role) is that long, so a cut one is never accepted by mistake.
_TEXT_CHARACTERS = 16
_QUICK_DTYPES = {"int": "i8", "label": "i8", "float": "f8", "text": f"U{_TEXT_CHARACTERS}"}


@contextmanager
def collection_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while a file becomes millions of small objects.

    Strings, lists and tuples hold no cycles here; without the pause, collections that
    find nothing take most of the time of a large upload (about 6x on 10^6 rows).
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def load_text(source: str | Path | bytes, file: str) -> str:
    """The file's text, decoded as UTF-8 (a leading byte-order mark is dropped)."""
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    # Spreadsheet exports often start with a BOM; it carries no newline, so lines stay right.
    data = data.removeprefix(codecs.BOM_UTF8)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise DataFormatError(
            f"not UTF-8 text (byte 0x{data[error.start]:02x})", file=file, line=line
        ) from None
    if not text.strip():
        raise DataFormatError("empty file", file=file)
    return text


def _lines(text: str) -> list[str]:
    # str.splitlines also breaks on form feeds and U+2028, which editors do not count.
    return [line.removesuffix("\r") for line in text.split("\n")]


def whitespace_fields(text: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every non-blank line, fields split on tabs or spaces."""
    return [
        (number, fields)
        for number, line in enumerate(_lines(text), start=1)
        if (fields := line.split())
    ]


def csv_fields(text: str, file: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every non-blank CSV record, fields stripped of spaces."""
    if not _NEEDS_CSV_MODULE.search(text):
        return _plain_csv_fields(text)
    reader = csv.reader(_lines(text), strict=True)
    numbered = []
    start = 1
    try:
        for record in reader:
            if record and not (len(record) == 1 and not record[0].strip()):
                numbered.append((start, [field.strip() for field in record]))
            start = reader.line_num + 1
    except csv.Error as error:
        raise DataFormatError(f"bad CSV quoting ({error})", file=file, line=start) from None
    return numbered


# Without quotes, NULs or bare carriage returns, a CSV record is one line split on commas:
# the csv module would give the same fields, at several times the cost on large uploads.
_NEEDS_CSV_MODULE = re.compile(r'["\x00]|\r(?!\n)')
_SPACE = re.compile(r"[^\S\n]")


def _plain_csv_fields(text: str) -> list[tuple[int, list[str]]]:
    """`csv_fields` of a file with no quoting: the fields need no parser."""
    strip = _SPACE.search(text.replace("\r\n", "\n")) is not None
    numbered = []
    for number, line in enumerate(_lines(text), start=1):
        fields = line.split(",")
        if strip:
            fields = [field.strip() for field in fields]
        if len(fields) > 1 or fields[0]:
            numbered.append((number, fields))
    return numbered


def quick_csv_columns(
    text: str, header: Sequence[str], kinds: Mapping[str, TextKind]
) -> dict[str, np.ndarray] | None:
    """The columns of a well-formed CSV file in one pass of numpy's C parser, else None.

    The quick path for large uploads: no Python object per row or field. `header` is the
    file's first line, split; every other line is a record of exactly those columns, each
    column parsed as its kind: "int" (and "label") a plain decimal integer (int64),
    "float" a decimal number (float64, possibly not finite), "text" the raw field (not
    stripped). Whatever the parser does not take (quotes, a field too few or too many, a
    blank line with spaces, an integral float such as "12.0" in an int column, an empty or
    bad value) gives None: the caller then reads the file with the strict parser, which accepts it
    or names the line. What it does take, it reads as the strict parser would: the caller
    must still refuse what the strict parser refuses (range, duplicates, roles, row count)
    and fall back to it to name the line.
    """
    if _NEEDS_CSV_MODULE.search(text):
        return None
    dtype = np.dtype([(column, _QUICK_DTYPES[kinds[column]]) for column in header])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" on a header-only file
            table = np.loadtxt(
                io.StringIO(text),
                dtype=dtype,
                delimiter=",",
                comments=None,
                quotechar=None,
                skiprows=1,
                ndmin=1,
            )
    except (ValueError, OverflowError):
        return None
    return {column: np.ascontiguousarray(table[column]) for column in header}


@dataclass(frozen=True)
class Rows:
    """The data rows of one file, all as wide as `columns`, with their line numbers."""

    file: str
    columns: tuple[str, ...]
    lines: np.ndarray  # int64 (N,), 1-based
    values: tuple[tuple[str, ...], ...]  # one tuple of N strings per column

    @classmethod
    def build(
        cls, numbered: list[tuple[int, list[str]]], columns: tuple[str, ...], file: str
    ) -> Rows:
        """Rows from (line number, fields) pairs; a line of the wrong width is an error."""
        width = len(columns)
        widths = np.fromiter(map(len, (fields for _, fields in numbered)), np.int64, len(numbered))
        wrong = np.flatnonzero(widths != width)
        if len(wrong):
            number, fields = numbered[int(wrong[0])]
            if len(fields) < width:
                raise DataFormatError(
                    f"too few fields: {len(fields)} of {width} ({', '.join(columns)})",
                    file=file,
                    line=number,
                    field=columns[len(fields)],
                )
            raise DataFormatError(
                f"too many fields: {len(fields)}, expected {width} ({', '.join(columns)})",
                file=file,
                line=number,
            )
        lines = np.fromiter((number for number, _ in numbered), np.int64, len(numbered))
        values = tuple(zip(*(fields for _, fields in numbered), strict=True))
        return cls(file, columns, lines, values or tuple(() for _ in columns))

    def __len__(self) -> int:
        return len(self.lines)

    def text(self, column: str) -> np.ndarray:
        """The raw strings of one column."""
        return np.array(self.values[self.columns.index(column)], dtype=str)

    def error(self, row: int, column: str | None, message: str) -> DataFormatError:
        return DataFormatError(message, file=self.file, line=int(self.lines[row]), field=column)

    def convert(self, kinds: Mapping[str, Kind]) -> dict[str, np.ndarray]:
        """Columns as int64 / finite float64 arrays (a "label" column: int64 agent ids, see
        `_to_labels`); the earliest bad line of any is an error."""
        converted: dict[str, np.ndarray] = {}
        first: tuple[int, int, str, str] | None = None  # (row, column order, column, message)
        for order, (column, kind) in enumerate(kinds.items()):
            values = self.values[self.columns.index(column)]
            result = _CONVERTERS[kind](values)
            if isinstance(result, _Problem):
                if first is None or (result.row, order) < first[:2]:
                    first = (result.row, order, column, result.message)
            else:
                converted[column] = result
        if first is not None:
            raise self.error(first[0], first[2], first[3])
        return converted

    def check_unique(
        self, time_column: str, time: np.ndarray, agent_column: str, agent: np.ndarray
    ) -> None:
        """No two rows may place one agent at the same time."""
        repeat = first_repeat(time, agent)
        if repeat is None:
            return
        row, twin = repeat
        raise self.error(
            row,
            agent_column,
            f"duplicate row for agent {self._field(agent_column, row)} at {time_column} "
            f"{self._field(time_column, row)}: already on line {int(self.lines[twin])}",
        )

    def _field(self, column: str, row: int) -> str:
        return self.values[self.columns.index(column)][row]

    def robot_ids(
        self, agent_column: str, agent: np.ndarray, is_robot: np.ndarray, role_column: str
    ) -> frozenset[int]:
        """Agents marked robot; an agent whose role changes between rows is an error."""
        change = first_role_change(agent, is_robot)
        if change is not None:
            row, first = change
            roles = self.text(role_column)
            raise self.error(
                row,
                role_column,
                f"agent {self._field(agent_column, row)} is {str(roles[row])!r} here but "
                f"{str(roles[first])!r} on line {int(self.lines[first])}: an agent cannot "
                "change between robot and human",
            )
        return frozenset(int(a) for a in np.unique(agent[is_robot]))

    def check_enough(self) -> None:
        """At least one observed + predicted window's worth of rows in the whole file."""
        if len(self) < MIN_ROWS:
            raise DataFormatError(
                f"too few rows: {len(self)}, need at least {MIN_ROWS} "
                f"({OBS_STEPS} observed + {PRED_STEPS} future steps)",
                file=self.file,
            )


def first_repeat(time: np.ndarray, agent: np.ndarray) -> tuple[int, int] | None:
    """(row, earlier row) of the first row in file order repeating an (agent, time) pair."""
    order = np.lexsort((np.arange(len(time)), time, agent))
    repeat = (agent[order][1:] == agent[order][:-1]) & (time[order][1:] == time[order][:-1])
    if not repeat.any():
        return None
    # The earliest repeated row in file order; the row sorted just before it is its
    # first occurrence, since ties are sorted by position in the file.
    candidates = np.flatnonzero(repeat)
    pick = candidates[np.argmin(order[candidates + 1])]
    return int(order[pick + 1]), int(order[pick])


def first_role_change(agent: np.ndarray, is_robot: np.ndarray) -> tuple[int, int] | None:
    """(row, the agent's first row) of the first row whose robot flag differs from it."""
    _, first_rows, inverse = np.unique(agent, return_index=True, return_inverse=True)
    changed = is_robot != is_robot[first_rows][inverse]
    if not changed.any():
        return None
    row = int(np.argmax(changed))
    return row, int(first_rows[inverse[row]])


@dataclass(frozen=True)
class _Problem:
    row: int
    message: str


def _value_problem(value: str) -> str | None:
    """Why one field is not a finite number, or None when it is one."""
    if not value:
        return "empty value"
    try:
        number = float(value)
    except ValueError:
        return f"not a number: {value!r}"
    return None if math.isfinite(number) else f"not a finite number: {value!r}"


def _to_float(values: tuple[str, ...]) -> np.ndarray | _Problem:
    try:
        numbers = np.fromiter(map(float, values), np.float64, len(values))
    except ValueError:
        # Only on a broken file: walk the column once to find the first bad field.
        for row, value in enumerate(values):
            problem = _value_problem(value)
            if problem is not None:
                return _Problem(row, problem)
        # float() rejected a value above, so the loop has returned.
        raise
    bad = ~np.isfinite(numbers)
    if bad.any():
        row = int(np.argmax(bad))
        return _Problem(row, f"not a finite number: {values[row]!r}")
    return numbers


def _to_int(values: tuple[str, ...]) -> np.ndarray | _Problem:
    try:
        return np.fromiter(map(int, values), np.int64, len(values))
    except (ValueError, OverflowError):
        # Integral floats such as ETH-UCY's "17.0" ids land here, mostly on the first value.
        pass
    numbers = _to_float(values)
    if isinstance(numbers, _Problem):
        return numbers
    fractional = numbers != np.round(numbers)
    too_large = np.abs(numbers) >= _EXACT_FLOAT_INTEGER
    bad = fractional | too_large
    if bad.any():
        row = int(np.argmax(bad))
        reason = "not an integer" if fractional[row] else "integer out of range"
        return _Problem(row, f"{reason}: {values[row]!r}")
    return numbers.astype(np.int64)


def _to_labels(values: tuple[str, ...]) -> np.ndarray | _Problem:
    """Agent ids: integers as numbers ("7" and "7.0" are one agent); a column with any
    other label ("ped_7") as text, each distinct label numbered in sorted order."""
    numbers = _to_int(values)
    if not isinstance(numbers, _Problem):
        return numbers
    if "" in values:
        return _Problem(values.index(""), "empty value")
    _, codes = np.unique(np.array(values, dtype=str), return_inverse=True)
    return codes.astype(np.int64)


_CONVERTERS = {"int": _to_int, "float": _to_float, "label": _to_labels}
