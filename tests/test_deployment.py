"""The deployment files, checked without a container engine (none exists on this machine).

What can be run here runs in CI instead (.ci/check_wheel: the wheel installs, migrates and
serves); these tests hold the invariants of the files a container engine would read.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
DOCKERFILE = REPO / "docker" / "Dockerfile"
COMPOSE = REPO / "docker" / "compose.yaml"


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined."""
    joined = DOCKERFILE.read_text().replace("\\\n", " ")
    lines = [line.strip() for line in joined.splitlines()]
    return [
        (line.split(None, 1)[0].upper(), line.split(None, 1)[1])
        for line in lines
        if line and not line.startswith("#")
    ]


def test_the_image_runs_immp_itself_as_pid_1() -> None:
    commands = [args for name, args in instructions() if name in ("CMD", "ENTRYPOINT")]
    assert len(commands) == 1
    # Exec form (a JSON array), so SIGTERM reaches `immp serve`, not a shell.
    argv = json.loads(commands[0])
    assert argv[:2] == ["immp", "serve"] and "sh" not in argv and "-c" not in argv


def test_dependencies_are_installed_before_the_source_is_copied() -> None:
    steps = instructions()
    copies = [i for i, (name, args) in enumerate(steps) if name == "COPY"]
    source_copy = min(i for i in copies if steps[i][1].split()[0] in ("immp_core", "service"))
    installs = [
        i for i, (name, args) in enumerate(steps) if name == "RUN" and "pip install" in args
    ]
    requirements = next(i for i in installs if "requirements" in steps[i][1])
    assert requirements < source_copy
    assert all(steps[i][1].split()[0] in ("pyproject.toml",) for i in copies if i < requirements)
    # The project's own install after the source adds no dependency the layer above lacks.
    assert any("--no-deps" in steps[i][1] for i in installs if i > source_copy)
    # Every runtime dependency (and the PostgreSQL driver) is in the dependencies layer.
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert "'dependencies'" in steps[requirements][1] and "'postgres'" in steps[requirements][1]
    assert project["optional-dependencies"]["postgres"]


def test_the_build_context_leaves_out_the_venv_caches_and_state() -> None:
    ignored = {
        line.strip()
        for line in (REPO / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    assert {".git", ".venv", ".cache", ".immp", "results"} <= ignored
    copied = [args.split()[0] for name, args in instructions() if name == "COPY"]
    assert not set(copied) & ignored


def test_compose_migrates_once_then_starts_two_replicas_on_one_database() -> None:
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    assert services["db"]["image"].startswith("postgres:15")
    migrate = services["migrate"]
    assert migrate["command"] == ["immp", "db", "upgrade"] and migrate["restart"] == "no"
    replicas = [name for name in services if name.startswith("api-")]
    assert len(replicas) == 2
    for name in replicas:
        api = services[name]
        # Each replica waits for the one-shot migration to have finished, not just started.
        assert api["depends_on"] == {"migrate": {"condition": "service_completed_successfully"}}
        assert "command" not in api  # the image's exec-form CMD
        env = api["environment"]
        assert env["IMMP_DATABASE_URL"] == migrate["environment"]["IMMP_DATABASE_URL"]
        assert env["IMMP_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert env["IMMP_MODE"] == "production"
        # Workers of either replica read the blobs the other one wrote.
        assert env["IMMP_BLOB_URL"].startswith("file:///var/lib/immp/")
        assert api["volumes"] == ["blobs:/var/lib/immp"]
    ports = [services[name]["ports"][0] for name in replicas]
    assert len(set(ports)) == 2 and all(p.startswith("127.0.0.1:") for p in ports)
