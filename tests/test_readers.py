"""Readers on the shipped files, a hand-written SIT file, and every malformed case."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from immp_core import OBS_STEPS, PRED_STEPS, STEP_SECONDS
from immp_core.data.readers import read_ethucy, read_sit, read_table, read_thor
from immp_core.data.tracks import Tracks, to_grid
from immp_core.errors import DataFormatError

ROOT = Path(__file__).resolve().parents[1]
ETH_UCY = ROOT / "data" / "eth_ucy" / "files"
THOR = ROOT / "data" / "thor"
SIT_FIXTURE = Path(__file__).parent / "fixtures" / "readers" / "sit_small.txt"


# ---------------------------------------------------------------- shipped ETH-UCY files


@pytest.mark.parametrize(
    ("name", "rows", "agents", "first"),
    [
        ("biwi_eth.txt", 5492, 360, (1, 780 / 25, 8.46, 3.59)),
        ("biwi_hotel.txt", 6543, 389, (1, 0.0, 1.41, -5.68)),
        ("crowds_zara02.txt", 9722, 204, (1, 0.4, 14.9352355744, 5.30707796623)),
        ("students001.txt", 21813, 415, (1, 0.0, 11.238836854, 3.7469588555)),
        ("uni_examples_val.txt", 481, 24, (95, 5940 / 25, 14.6694181409, 7.59129090929)),
    ],
)
def test_ethucy_shipped_file(
    name: str, rows: int, agents: int, first: tuple[int, float, float, float]
) -> None:
    tracks = read_ethucy(ETH_UCY / name)
    assert len(tracks) == rows
    assert len(tracks.agents) == agents
    assert tracks.source == name
    assert tracks.robot_ids == frozenset()
    assert tracks.agent_id.dtype == np.int64
    assert tracks.t.dtype == tracks.x.dtype == tracks.y.dtype == np.float64
    assert int(tracks.agent_id[0]) == first[0]
    assert (tracks.t[0], tracks.x[0], tracks.y[0]) == pytest.approx(first[1:], rel=0, abs=1e-12)


def test_ethucy_every_shipped_file_reads_whole_on_the_step_grid() -> None:
    paths = sorted(ETH_UCY.glob("*.txt"))
    assert len(paths) == 22
    for path in paths:
        tracks = read_ethucy(path)
        lines = [line.split("\t") for line in path.read_text().splitlines() if line.strip()]
        assert len(tracks) == len(lines), path.name
        last = lines[-1]
        assert tracks.agent_id[-1] == int(float(last[1]))
        assert tracks.x[-1] == float(last[2]) and tracks.y[-1] == float(last[3])
        # Annotated every 10th frame at 25 fps: every time sits on the 0.4 s clock.
        steps = tracks.t / STEP_SECONDS
        np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-9)


# ---------------------------------------------------------------- shipped THÖR runs


@pytest.mark.parametrize(
    ("relative", "rows", "agents", "first", "last_time"),
    [
        ("thor1/exp-1-run-2.csv", 2180, 87, (12001, 0.02, -0.046, -3.443), 255.02),
        ("thor3/exp-3-run-2.csv", 2721, 126, (32001, 0.02, 3.638, 5.071), 290.66),
    ],
)
def test_thor_shipped_run(
    relative: str, rows: int, agents: int, first: tuple[int, float, float, float], last_time: float
) -> None:
    tracks = read_thor(THOR / relative)
    assert len(tracks) == rows
    assert len(tracks.agents) == agents
    assert tracks.source == Path(relative).name
    assert tracks.robot_ids == frozenset()
    assert int(tracks.agent_id[0]) == first[0]
    np.testing.assert_allclose([tracks.t[0], tracks.x[0], tracks.y[0]], first[1:], rtol=0, atol=0)
    assert tracks.t.max() == last_time


@pytest.mark.parametrize("relative", ["thor1/exp-1-run-2.csv", "thor3/exp-3-run-2.csv"])
def test_thor_tracks_resample_onto_one_common_grid(relative: str) -> None:
    tracks = read_thor(THOR / relative)
    # The raw clocks differ per track: not every sample is on a 0.4 s grid from t0.
    raw_steps = (tracks.t - tracks.t.min()) / STEP_SECONDS
    assert np.abs(raw_steps - np.round(raw_steps)).max() > 0.1

    grid = to_grid(tracks)
    assert grid.step == STEP_SECONDS and grid.t0 == tracks.t.min()
    assert grid.num_steps == int((tracks.t.max() - tracks.t.min()) / STEP_SECONDS + 1e-6) + 1
    assert list(grid.agent_ids) == list(tracks.agents)
    # About one grid point per raw sample (raw tracks sample every ~0.41 s).
    assert 0.9 * len(tracks) < grid.present.sum() <= 1.05 * len(tracks)
    present = grid.positions[grid.present]
    assert tracks.x.min() <= present[:, 0].min() and present[:, 0].max() <= tracks.x.max()
    assert tracks.y.min() <= present[:, 1].min() and present[:, 1].max() <= tracks.y.max()
    times = grid.t0 + grid.step * np.arange(grid.num_steps)
    checked = 0
    for column, agent in enumerate(grid.agent_ids):
        mine = tracks.agent_id == agent
        order = np.argsort(tracks.t[mine])
        raw_t, raw_x, raw_y = tracks.t[mine][order], tracks.x[mine][order], tracks.y[mine][order]
        steps = grid.present[:, column]
        if not steps.any():
            continue
        # Every grid point lies inside the agent's own raw time span, linearly interpolated.
        assert raw_t[0] - 1e-6 <= times[steps].min() and times[steps].max() <= raw_t[-1] + 1e-6
        np.testing.assert_allclose(
            grid.positions[steps, column, 0], np.interp(times[steps], raw_t, raw_x), atol=1e-9
        )
        np.testing.assert_allclose(
            grid.positions[steps, column, 1], np.interp(times[steps], raw_t, raw_y), atol=1e-9
        )
        checked += 1
    assert checked >= 0.9 * len(grid.agent_ids)


# ---------------------------------------------------------------- SIT (hand-written file)


def test_sit_fixture_marks_the_husky_as_robot() -> None:
    tracks = read_sit(SIT_FIXTURE)
    assert len(tracks) == 40
    assert list(tracks.agents) == [0, 1, 2, 3]
    assert tracks.robot_ids == frozenset({0})
    assert tracks.source == "sit_small.txt"
    # Row 4 is "1 husky 0 0.10 0.00 0.000": frame 1 at 10 Hz.
    assert (tracks.agent_id[3], tracks.t[3], tracks.x[3], tracks.y[3]) == (0, 0.1, 0.1, 0.0)
    cyclist = tracks.agent_id == 3
    np.testing.assert_allclose(tracks.t[cyclist], [0.4, 0.5, 0.6, 0.7])

    grid = to_grid(tracks)
    assert grid.num_steps == 3  # t = 0.0, 0.4, 0.8 within frames 0..11
    assert list(grid.is_robot) == [True, False, False, False]
    np.testing.assert_allclose(grid.positions[:, 0, 0], [0.0, 0.4, 0.8], atol=1e-12)
    assert list(grid.present[:, 3]) == [False, True, False]


# ---------------------------------------------------------------- upload table


def _table_lines(header: str, agents: tuple[int, ...] = (-7, 4), steps: int = 12) -> list[str]:
    lines = [header]
    for frame in range(steps):
        for agent in agents:
            values = {
                "frame": str(frame),
                "agent_id": str(agent),
                "x": f"{0.1 * frame + agent:.2f}",
                "y": f"{-0.2 * frame:.2f}",
                "role": "robot" if agent == agents[0] else "human",
            }
            lines.append(",".join(values[column] for column in header.split(",")))
    return lines


def test_table_columns_in_any_order_with_roles(tmp_path: Path) -> None:
    text = "\n".join(_table_lines("y,role,x,agent_id,frame")) + "\n"
    from_bytes = read_table(text.encode(), 5.0, "upload.csv")
    path = tmp_path / "on_disk.csv"
    path.write_text(text)
    from_path = read_table(path, 5.0, "upload.csv")
    for tracks in (from_bytes, from_path):
        assert len(tracks) == 24
        assert tracks.source == "upload.csv"
        assert tracks.robot_ids == frozenset({-7})
        assert list(tracks.agent_id[:2]) == [-7, 4]
        # Row 3 of the data is frame 1 of agent -7: t = 1 / 5 fps, x = 0.1 - 7.
        np.testing.assert_allclose([tracks.t[2], tracks.x[2], tracks.y[2]], [0.2, -6.9, -0.2])


def test_table_without_role_column_has_no_robot() -> None:
    text = "\n".join(_table_lines("frame,agent_id,x,y"))
    tracks = read_table(text.encode(), 2.5, "plain.csv")
    assert tracks.robot_ids == frozenset()
    assert len(tracks) == 24 and tracks.t[-1] == 11 / 2.5


def test_table_accepts_bom_crlf_integral_float_frames_and_huge_ids() -> None:
    big = 2**53 + 1  # not representable as float64: must be read as an integer
    lines = ["frame , agent_id,x,y"]
    lines += [f"{frame}.0,{big},{frame},0" for frame in range(10)]
    lines += [f"{frame},{-big},0,{frame}" for frame in range(10)]
    data = b"\xef\xbb\xbf" + "\r\n".join(lines).encode() + b"\r\n"
    tracks = read_table(data, 10, "excel.csv")
    assert len(tracks) == 20
    assert list(np.unique(tracks.agent_id)) == [-big, big]
    np.testing.assert_allclose(tracks.t[:3], [0.0, 0.1, 0.2])


@pytest.mark.parametrize("fps", [0, -2.5, float("nan"), float("inf"), True, "10"])
def test_table_rejects_bad_frame_rate(fps: object) -> None:
    data = "\n".join(_table_lines("frame,agent_id,x,y")).encode()
    with pytest.raises(DataFormatError) as caught:
        read_table(data, fps, "upload.csv")  # type: ignore[arg-type]
    assert (caught.value.file, caught.value.line, caught.value.field) == ("upload.csv", None, "fps")


@pytest.mark.parametrize(
    ("header", "field", "message"),
    [
        ("frame,agent_id,x", "y", "missing column"),
        ("frame,agent_id,x,y,z", "z", "unknown column"),
        ("frame,agent_id,x,y,rol", "rol", "unknown column"),
        ("frame,agent_id,x,x,y", "x", "appears twice"),
        ("Frame,agent_id,x,y", "Frame", "unknown column"),
        ("0,1,2.5,3.5", None, "no header row"),
        ("frame;agent_id;x;y", None, "separated by commas"),
    ],
)
def test_table_header_problems(header: str, field: str | None, message: str) -> None:
    lines = ["", *_table_lines("frame,agent_id,x,y")]
    lines[1] = header
    with pytest.raises(DataFormatError) as caught:
        read_table("\n".join(lines).encode(), 2.5, "upload.csv")
    error = caught.value
    assert (error.file, error.line, error.field) == ("upload.csv", 2, field)
    assert message in str(error)


# ---------------------------------------------------------------- malformed input, every format


@dataclass(frozen=True)
class Format:
    """How to write a valid file of one format, and which columns the cases break."""

    name: str
    read: Callable[[Path], Tracks]
    columns: tuple[str, ...]
    separator: str
    header: bool
    time: str
    agent: str
    x: str
    y: str
    role: str | None  # the column whose value says robot or human

    def rows(self, count: int = 24) -> list[list[str]]:
        """`count` rows: 3 agents, agent 0 the robot where the format has roles."""
        out = []
        for row in range(count):
            step, agent = divmod(row, 3)
            x, y = f"{0.3 * step:.2f}", f"{agent - 0.1 * step:.2f}"
            thor_time = f"{0.41 * step + 0.05 * agent:.2f}"
            out.append(
                {
                    "ethucy": [f"{10 * step}.0", f"{agent}.0", x, y],
                    "thor": [thor_time, str(1000 + agent), x, y, "0.7", "1.5"],
                    "sit": [
                        str(step),
                        "husky" if agent == 0 else "pedestrian",
                        str(agent),
                        x,
                        y,
                        "0",
                    ],
                    "table": [str(step), str(agent), x, y, "robot" if agent == 0 else "human"],
                }[self.name]
            )
        return out

    def text(self, rows: list[list[str]]) -> str:
        lines = [self.separator.join(self.columns)] if self.header else []
        return "\n".join(lines + [self.separator.join(row) for row in rows]) + "\n"

    def line(self, row: int) -> int:
        """The 1-based file line of data row `row`."""
        return row + 1 + int(self.header)

    def column(self, name: str) -> int:
        return self.columns.index(name)


FORMATS = [
    Format(
        "ethucy",
        read_ethucy,
        ("frame", "ped_id", "x", "y"),
        "\t",
        False,
        "frame",
        "ped_id",
        "x",
        "y",
        None,
    ),
    Format(
        "thor",
        read_thor,
        ("time_s", "person_id", "x_m", "y_m", "speed_m_s", "motion_angle_rad"),
        ",",
        False,
        "time_s",
        "person_id",
        "x_m",
        "y_m",
        None,
    ),
    Format(
        "sit",
        read_sit,
        ("frame", "class", "id", "x", "y", "yaw"),
        " ",
        False,
        "frame",
        "id",
        "x",
        "y",
        "class",
    ),
    Format(
        "table",
        lambda path: read_table(path, 2.5, path.name),
        ("frame", "agent_id", "x", "y", "role"),
        ",",
        True,
        "frame",
        "agent_id",
        "x",
        "y",
        "role",
    ),
]
BY_NAME = {fmt.name: fmt for fmt in FORMATS}


def _read_error(fmt: Format, data: bytes, tmp_path: Path) -> DataFormatError:
    path = tmp_path / f"broken-{fmt.name}.txt"
    path.write_bytes(data)
    with pytest.raises(DataFormatError) as caught:
        fmt.read(path)
    assert caught.value.file in (str(path), path.name)
    assert caught.value.code == "data_format"
    return caught.value


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
def test_valid_rows_read_back(fmt: Format, tmp_path: Path) -> None:
    # The baseline every broken case below departs from, at exactly the minimum row count.
    rows = fmt.rows(OBS_STEPS + PRED_STEPS)
    path = tmp_path / "ok.txt"
    path.write_text(fmt.text(rows))
    tracks = fmt.read(path)
    assert len(tracks) == 20
    assert tracks.x[7] == float(rows[7][fmt.column(fmt.x)])
    assert tracks.robot_ids == (frozenset({0}) if fmt.role else frozenset())


def _set(row: int, column: str, value: str) -> Callable[[Format, list[list[str]]], None]:
    def change(fmt: Format, rows: list[list[str]]) -> None:
        rows[row][fmt.column(getattr(fmt, column))] = value

    return change


# (case id, change to the rows, data row of the error, column role of the field, message)
VALUE_CASES = [
    ("x-not-a-number", _set(6, "x", "abc"), 6, "x", "not a number: 'abc'"),
    ("y-nan", _set(7, "y", "nan"), 7, "y", "not a finite number: 'nan'"),
    ("y-NaN", _set(7, "y", "NaN"), 7, "y", "not a finite number"),
    ("x-inf", _set(8, "x", "inf"), 8, "x", "not a finite number: 'inf'"),
    ("y-minus-infinity", _set(9, "y", "-Infinity"), 9, "y", "not a finite number"),
    ("x-overflow", _set(9, "x", "1e999"), 9, "x", "not a finite number"),
    # Two problems: the earlier line is reported even though its column comes later.
    (
        "earliest-line-wins",
        lambda fmt, rows: (_set(3, "y", "oops")(fmt, rows), _set(9, "time", "oops")(fmt, rows)),
        3,
        "y",
        "not a number: 'oops'",
    ),
]


# The recorded formats number their agents; the upload table takes any label
# (tests/test_table_clock_and_labels.py).
NUMBERED_AGENT_CASES = [
    ("agent-fractional", _set(5, "agent", "1.5"), 5, "agent", "not an integer: '1.5'"),
    ("agent-not-a-number", _set(5, "agent", "bob"), 5, "agent", "not a number: 'bob'"),
    ("agent-nan", _set(5, "agent", "nan"), 5, "agent", "not a finite number"),
]
BAD_VALUES = [
    pytest.param(fmt, *case, id=f"{case[0]}-{fmt.name}")
    for fmt in FORMATS
    for case in VALUE_CASES + (NUMBERED_AGENT_CASES if fmt.name != "table" else [])
]


@pytest.mark.parametrize(("fmt", "case", "change", "row", "column", "message"), BAD_VALUES)
def test_bad_value(
    fmt: Format,
    case: str,
    change: Callable[[Format, list[list[str]]], None],
    row: int,
    column: str,
    message: str,
    tmp_path: Path,
) -> None:
    rows = fmt.rows()
    change(fmt, rows)
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(row), getattr(fmt, column))
    assert message in str(error)
    assert f":{fmt.line(row)}: field '{getattr(fmt, column)}'" in str(error)


# The upload table's frame is any clock reading (tests/test_table_clock_and_labels.py).
@pytest.mark.parametrize("fmt", [BY_NAME["ethucy"], BY_NAME["sit"]], ids=lambda f: f.name)
def test_fractional_frame(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    _set(4, "time", "3.5")(fmt, rows)
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(4), fmt.time)
    assert "not an integer: '3.5'" in str(error)


@pytest.mark.parametrize("fmt", [BY_NAME["thor"], BY_NAME["table"]], ids=lambda f: f.name)
def test_empty_csv_field(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    _set(6, "x", "")(fmt, rows)
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(6), fmt.x)
    assert str(error).endswith("empty value")


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
def test_too_few_fields(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    rows[4] = rows[4][:-2]
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(4), fmt.columns[-2])
    assert f"too few fields: {len(fmt.columns) - 2} of {len(fmt.columns)}" in str(error)


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
def test_too_many_fields(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    rows[11].append("9")
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(11), None)
    assert "too many fields" in str(error)


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
def test_duplicate_time_and_agent(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    rows[10] = list(rows[3])
    rows[15] = list(rows[3])  # a third copy later: the first repeat is the one reported
    rows[10][fmt.column(fmt.x)] = "5.0"  # same agent and time, other position: still a duplicate
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(10), fmt.agent)
    assert f"already on line {fmt.line(3)}" in str(error)


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
def test_too_few_rows(fmt: Format, tmp_path: Path) -> None:
    error = _read_error(fmt, fmt.text(fmt.rows(OBS_STEPS + PRED_STEPS - 1)).encode(), tmp_path)
    assert (error.line, error.field) == (None, None)
    assert "too few rows: 19, need at least 20" in str(error)


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
@pytest.mark.parametrize("data", [b"", b"\n  \n\t\r\n"], ids=["zero-bytes", "blank-lines"])
def test_empty_file(fmt: Format, data: bytes, tmp_path: Path) -> None:
    error = _read_error(fmt, data, tmp_path)
    assert (error.line, error.field) == (None, None)
    assert str(error) == f"{error.file}: empty file"


def test_table_header_only_is_too_few_rows() -> None:
    with pytest.raises(DataFormatError, match="too few rows: 0"):
        read_table(b"frame,agent_id,x,y\n", 2.5, "upload.csv")


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
def test_not_utf8(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    _set(2, "x", "BAD")(fmt, rows)
    data = fmt.text(rows).encode().replace(b"BAD", b"1.\xe9")  # Latin-1 text, not UTF-8
    error = _read_error(fmt, data, tmp_path)
    assert (error.line, error.field) == (fmt.line(2), None)
    assert "not UTF-8 text (byte 0xe9)" in str(error)


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda fmt: fmt.name)
def test_blank_lines_keep_editor_line_numbers(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    _set(6, "y", "oops")(fmt, rows)
    lines = fmt.text(rows).split("\n")
    # Two blank lines (one with spaces) just before data row 6.
    lines[fmt.line(6) - 1 : fmt.line(6) - 1] = ["", "   "]
    error = _read_error(fmt, "\n".join(lines).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(6) + 2, fmt.y)


@pytest.mark.parametrize("fmt", [BY_NAME["sit"], BY_NAME["table"]], ids=lambda f: f.name)
def test_agent_changes_role(fmt: Format, tmp_path: Path) -> None:
    rows = fmt.rows()
    assert fmt.role is not None
    rows[13][fmt.column(fmt.role)] = "husky" if fmt.name == "sit" else "robot"  # agent 1
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(13), fmt.role)
    assert f"agent 1 is {rows[13][fmt.column(fmt.role)]!r} here" in str(error)
    assert f"on line {fmt.line(1)}" in str(error)


@pytest.mark.parametrize("role", ["pilot", "Robot", ""])
def test_table_unknown_role(role: str, tmp_path: Path) -> None:
    fmt = BY_NAME["table"]
    rows = fmt.rows()
    rows[9][fmt.column("role")] = role
    error = _read_error(fmt, fmt.text(rows).encode(), tmp_path)
    assert (error.line, error.field) == (fmt.line(9), "role")
    assert f"unknown role {role!r} (expected 'robot' or 'human')" in str(error)


def test_table_bad_quoting_names_the_line() -> None:
    lines = _table_lines("frame,agent_id,x,y")
    lines[5] = '2,-7,"1.5"x,0'
    with pytest.raises(DataFormatError) as caught:
        read_table("\n".join(lines).encode(), 2.5, "upload.csv")
    assert caught.value.line == 6
    assert "bad CSV quoting" in str(caught.value)
