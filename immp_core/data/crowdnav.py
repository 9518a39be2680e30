"""CrowdNav circle crossing: episodes simulated with real ORCA (RVO2 via pyrvo), and read back.

The setting of CrowdNav (Chen et al., ICRA 2019) with the robot invisible to the humans:
`NUM_HUMANS` humans start on a circle of radius `CIRCLE_RADIUS` (uniform angle, each
coordinate jittered by up to `START_NOISE`) and walk to the point opposite their start,
avoiding each other with ORCA. The humans' simulator has no robot in it, so they never
react to it. The robot goes from (0, -R) to (0, R) and avoids the humans with its own ORCA
step: a second simulator holding the robot and a copy of every human at its current
position and velocity, of which only the robot's new velocity is kept. ORCA assumes the
others take half of the avoidance, which invisible humans never do, so the robot plans
with its radius grown by `ROBOT_SAFETY_MARGIN`. A run in which the robot still touches a
human (centres closer than the two radii at any ORCA step) or misses the time limit is
redrawn from the episode's own random generator, so every kept episode is a robot that
reaches its goal without contact.

Both simulators advance every `SIM_STEP` seconds; positions are saved every
`STEP_SECONDS` (0.4 s, the clock of every other domain). An episode ends at the first
saved frame where the robot is within `ROBOT_RADIUS` of its goal, but never before it has
`MIN_FRAMES` frames: a robot that arrives earlier holds its goal (its preferred velocity
shrinks to zero there) while the humans walk on; humans that arrive stand on their goals.
Episode k draws its randomness from `numpy.random.default_rng([seed, k])` alone, so it is
the same whatever number of episodes is generated.

Generate the committed file with::

    python -m immp_core.data.crowdnav --episodes 3000 --seed 0 \
        --out data/crowdnav/episodes.csv.gz

The file is gzip'd CSV `episode,frame,agent_id,x,y,role` (robot id 0, humans 1..N,
metres with `DECIMALS` decimals, time = frame * 0.4 s), written with a fixed compression
level and a zero gzip timestamp so the same seed gives the same bytes.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import gzip
import io
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from immp_core import OBS_STEPS, PRED_STEPS, STEP_SECONDS
from immp_core.data.tracks import Tracks
from immp_core.errors import DataFormatError, ImmpError, InvalidParameterError

CIRCLE_RADIUS = 4.0
NUM_HUMANS = 5
HUMAN_RADIUS = 0.3
ROBOT_RADIUS = 0.3
PREFERRED_SPEED = 1.0  # m/s, humans and robot alike
START_NOISE = 0.5  # metres, uniform in [-noise, noise] on each coordinate of a start
# A start closer than this to any placed start or goal is redrawn, so nobody spawns in contact.
MIN_SPAWN_GAP = 2 * HUMAN_RADIUS + 0.2
ROBOT_SAFETY_MARGIN = 0.3  # metres added to the robot's radius in its own ORCA step
SIM_STEP = 0.1  # seconds per ORCA step
SUBSTEPS = round(STEP_SECONDS / SIM_STEP)
TIME_LIMIT = 25.0  # seconds
MIN_FRAMES = OBS_STEPS + PRED_STEPS  # one full observation + prediction window
MAX_FRAMES = int(TIME_LIMIT / STEP_SECONDS + 1e-9) + 1
DECIMALS = 3
GZIP_LEVEL = 9

# ORCA settings shared by both simulators: look 10 m around, at up to 10 neighbours, and
# resolve conflicts expected within 5 s.
NEIGHBOR_DIST = 10.0
MAX_NEIGHBORS = 10
TIME_HORIZON = 5.0
TIME_HORIZON_OBSTACLES = 5.0

ROBOT_ID = 0
COLUMNS = ("episode", "frame", "agent_id", "x", "y", "role")
ROLES = ("robot", "human")


@dataclass(frozen=True)
class Episode:
    """One simulated episode: saved positions of the robot (column 0) and the humans."""

    index: int
    positions: np.ndarray  # float64 (frames, 1 + NUM_HUMANS, 2)
    attempts: int  # draws it took to get a run without contact or timeout

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])


def _orca_simulator() -> Any:
    """An empty RVO2 simulator with this module's ORCA settings (pyrvo: the extra `sim`)."""
    try:
        import pyrvo
    except ModuleNotFoundError as exc:
        raise ImmpError(
            "generating CrowdNav needs the ORCA simulator: pip install 'immp-zoo[sim]'",
            code="missing_dependency",
        ) from exc
    return pyrvo.RVOSimulator(
        SIM_STEP,
        NEIGHBOR_DIST,
        MAX_NEIGHBORS,
        TIME_HORIZON,
        TIME_HORIZON_OBSTACLES,
        HUMAN_RADIUS,
        PREFERRED_SPEED,
    )


def _spawn_humans(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (NUM_HUMANS, 2): noisy points on the circle and their opposites."""
    # Every placed agent's start and goal; a goal is the mirror of its start, so keeping a
    # new start off all of these keeps its goal off them too.
    taken = [np.array([0.0, -CIRCLE_RADIUS]), np.array([0.0, CIRCLE_RADIUS])]
    starts: list[np.ndarray] = []
    while len(starts) < NUM_HUMANS:
        angle = rng.uniform(0.0, 2.0 * math.pi)
        noise = rng.uniform(-START_NOISE, START_NOISE, size=2)
        start = CIRCLE_RADIUS * np.array([math.cos(angle), math.sin(angle)]) + noise
        if all(np.linalg.norm(start - point) >= MIN_SPAWN_GAP for point in taken):
            starts.append(start)
            taken += [start, -start]
    return np.array(starts), -np.array(starts)


def _preferred_velocity(position: tuple[float, float], goal: np.ndarray) -> tuple[float, float]:
    """Toward the goal at the preferred speed, slowing so as to stop on it, not overshoot."""
    dx, dy = float(goal[0]) - position[0], float(goal[1]) - position[1]
    distance = math.hypot(dx, dy)
    if distance < 1e-9:
        return (0.0, 0.0)
    speed = min(PREFERRED_SPEED, distance / SIM_STEP)
    return (dx / distance * speed, dy / distance * speed)


def _run(human_starts: np.ndarray, human_goals: np.ndarray) -> np.ndarray | None:
    """Saved frames of one run, or None if the robot touched a human or timed out."""
    robot_goal = np.array([0.0, CIRCLE_RADIUS])
    crowd = _orca_simulator()
    humans = [crowd.add_agent(tuple(map(float, start))) for start in human_starts]
    # The robot's own planner: the robot plus copies of the humans, refreshed every step.
    planner = _orca_simulator()
    robot = planner.add_agent((0.0, -CIRCLE_RADIUS))
    planner.set_agent_radius(robot, ROBOT_RADIUS + ROBOT_SAFETY_MARGIN)
    human_copies = [planner.add_agent(tuple(map(float, start))) for start in human_starts]

    def snapshot() -> np.ndarray:
        robot_xy = planner.get_agent_position(robot).to_tuple()
        return np.array([robot_xy, *(crowd.get_agent_position(h).to_tuple() for h in humans)])

    frames = [snapshot()]
    while len(frames) < MAX_FRAMES:
        for _ in range(SUBSTEPS):
            for human, copy, goal in zip(humans, human_copies, human_goals, strict=True):
                position = crowd.get_agent_position(human).to_tuple()
                velocity = crowd.get_agent_velocity(human).to_tuple()
                planner.set_agent_position(copy, position)
                planner.set_agent_velocity(copy, velocity)
                planner.set_agent_pref_velocity(copy, velocity)
                crowd.set_agent_pref_velocity(human, _preferred_velocity(position, goal))
            robot_position = planner.get_agent_position(robot).to_tuple()
            planner.set_agent_pref_velocity(robot, _preferred_velocity(robot_position, robot_goal))
            # Both step from the same state at time t; what `planner` does with the copies is
            # thrown away (they are overwritten before the next step): `crowd` is the truth.
            planner.do_step()
            crowd.do_step()
            state = snapshot()
            if np.linalg.norm(state[1:] - state[0], axis=1).min() < ROBOT_RADIUS + HUMAN_RADIUS:
                return None
        frames.append(state)
        arrived = np.linalg.norm(state[0] - robot_goal) < ROBOT_RADIUS
        if arrived and len(frames) >= MIN_FRAMES:
            return np.stack(frames)
    return None


def simulate_episode(seed: int, index: int) -> Episode:
    """Episode `index` of the dataset seeded with `seed`, independent of all other episodes.

    Failed runs happen because ORCA's reciprocity assumption fails against humans that
    ignore the robot, and because it can deadlock behind humans standing on their goals.
    """
    rng = np.random.default_rng([seed, index])
    attempts = 0
    while True:
        attempts += 1
        positions = _run(*_spawn_humans(rng))
        if positions is not None:
            return Episode(index=index, positions=positions, attempts=attempts)


def _number(value: float) -> str:
    text = f"{value:.{DECIMALS}f}"
    # "-0.000" and "0.000" are the same coordinate; write one spelling.
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def episode_lines(episode: Episode) -> Iterator[str]:
    """The episode's CSV rows (no header), frame by frame, robot first."""
    for frame, agents in enumerate(episode.positions):
        for agent_id, (x, y) in enumerate(agents):
            role = "robot" if agent_id == ROBOT_ID else "human"
            yield f"{episode.index},{frame},{agent_id},{_number(x)},{_number(y)},{role}\n"


def write_crowdnav(
    path: str | Path, num_episodes: int, seed: int, *, progress: bool = True
) -> list[Episode]:
    """Simulate episodes 0..num_episodes-1 and write them as deterministic gzip'd CSV."""
    if num_episodes < 1:
        raise InvalidParameterError(f"need at least one episode, got {num_episodes}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    episodes = []
    text = io.StringIO()
    text.write(",".join(COLUMNS) + "\n")
    for index in tqdm(range(num_episodes), desc="crowdnav", unit="ep", disable=not progress):
        episode = simulate_episode(seed, index)
        episodes.append(episode)
        text.writelines(episode_lines(episode))
    with (
        path.open("wb") as raw,
        gzip.GzipFile(
            filename="", mode="wb", fileobj=raw, compresslevel=GZIP_LEVEL, mtime=0
        ) as packed,
    ):
        packed.write(text.getvalue().encode("ascii"))
    return episodes


def _parse_int(text: str, *, file: str, line: int, field: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise DataFormatError(
            f"not an integer: {text!r}", file=file, line=line, field=field
        ) from None
    if value < 0:
        raise DataFormatError(f"negative: {value}", file=file, line=line, field=field)
    return value


def _parse_float(text: str, *, file: str, line: int, field: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DataFormatError(
            f"not a number: {text!r}", file=file, line=line, field=field
        ) from None
    if not math.isfinite(value):
        raise DataFormatError(f"not finite: {text!r}", file=file, line=line, field=field)
    return value


@dataclass
class _EpisodeRows:
    """One episode's columns as they are read, and what is needed to validate the next row."""

    agent_id: list[int] = dataclasses.field(default_factory=list)
    frame: list[int] = dataclasses.field(default_factory=list)
    x: list[float] = dataclasses.field(default_factory=list)
    y: list[float] = dataclasses.field(default_factory=list)
    robots: set[int] = dataclasses.field(default_factory=set)
    humans: set[int] = dataclasses.field(default_factory=set)
    seen: set[tuple[int, int]] = dataclasses.field(default_factory=set)  # (frame, agent_id)


def read_crowdnav(path: str | Path) -> list[Tracks]:
    """One Tracks per episode of a generated CrowdNav file (gzip'd or plain CSV)."""
    path = Path(path)
    name = str(path)
    try:
        data = path.read_bytes()
        if data[:2] == b"\x1f\x8b":
            data = gzip.decompress(data)
        text = data.decode("ascii")
    except (OSError, EOFError, UnicodeDecodeError, gzip.BadGzipFile) as exc:
        raise DataFormatError(f"cannot read: {exc}", file=name) from None
    rows = csv.reader(io.StringIO(text))
    header = next(rows, None)
    if header is None or tuple(header) != COLUMNS:
        raise DataFormatError(f"header must be {','.join(COLUMNS)}", file=name, line=1)
    episodes: dict[int, _EpisodeRows] = {}
    for line, row in enumerate(rows, start=2):
        if len(row) != len(COLUMNS):
            raise DataFormatError(
                f"expected {len(COLUMNS)} fields, got {len(row)}", file=name, line=line
            )
        episode = _parse_int(row[0], file=name, line=line, field="episode")
        frame = _parse_int(row[1], file=name, line=line, field="frame")
        agent = _parse_int(row[2], file=name, line=line, field="agent_id")
        x = _parse_float(row[3], file=name, line=line, field="x")
        y = _parse_float(row[4], file=name, line=line, field="y")
        role = row[5]
        if role not in ROLES:
            raise DataFormatError(f"unknown role {role!r}", file=name, line=line, field="role")
        rows_of = episodes.setdefault(episode, _EpisodeRows())
        if (frame, agent) in rows_of.seen:
            raise DataFormatError(
                f"duplicate (frame {frame}, agent {agent}) in episode {episode}",
                file=name,
                line=line,
                field="agent_id",
            )
        (rows_of.robots if role == "robot" else rows_of.humans).add(agent)
        if agent in rows_of.robots and agent in rows_of.humans:
            raise DataFormatError(
                f"agent {agent} is both robot and human in episode {episode}",
                file=name,
                line=line,
                field="role",
            )
        rows_of.seen.add((frame, agent))
        rows_of.agent_id.append(agent)
        rows_of.frame.append(frame)
        rows_of.x.append(x)
        rows_of.y.append(y)
    if not episodes:
        raise DataFormatError("no rows", file=name)
    tracks = []
    for episode, rows_of in sorted(episodes.items()):
        if len(rows_of.robots) != 1:
            raise DataFormatError(
                f"episode {episode} has {len(rows_of.robots)} robots, expected 1",
                file=name,
                field="role",
            )
        tracks.append(
            Tracks(
                agent_id=np.array(rows_of.agent_id, dtype=np.int64),
                t=np.array(rows_of.frame, dtype=np.float64) * STEP_SECONDS,
                x=np.array(rows_of.x, dtype=np.float64),
                y=np.array(rows_of.y, dtype=np.float64),
                robot_ids=frozenset(rows_of.robots),
                source=f"{name}#episode={episode}",
            )
        )
    return tracks


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m immp_core.data.crowdnav",
        description="Simulate CrowdNav circle-crossing episodes with ORCA (pyrvo).",
    )
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes")
    parser.add_argument("--seed", type=int, required=True, help="base seed of every episode")
    parser.add_argument("--out", type=Path, required=True, help="output .csv.gz")
    args = parser.parse_args(argv)
    episodes = write_crowdnav(args.out, args.episodes, args.seed)
    frames = np.array([e.num_frames for e in episodes])
    redrawn = sum(e.attempts - 1 for e in episodes)
    print(
        f"{len(episodes)} episodes, {int(frames.sum())} frames "
        f"(min {frames.min()}, median {int(np.median(frames))}, max {frames.max()}), "
        f"{redrawn} runs redrawn; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
