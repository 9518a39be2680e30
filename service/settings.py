"""Service settings from `IMMP_*` environment variables, built by the app factory."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from urllib.parse import urlsplit

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url

from immp_core.models.limits import ModelLimits
from service.errors import InsecureSettingsError

# Secrets that ship in examples and compose files; production must replace them.
PLACEHOLDER_SECRETS = frozenset(
    {"", "changeme", "change-me", "password", "secret", "immp", "postgres", "admin", "example"}
)
MIN_PRODUCTION_TOKEN_LENGTH = 32


class Mode(StrEnum):
    DEV = "dev"
    PRODUCTION = "production"


class ExecutorKind(StrEnum):
    """Where merge jobs run: spawned processes on each replica, or tasks on a Ray cluster."""

    LOCAL = "local"
    RAY = "ray"


class Settings(BaseSettings):
    """Where the service keeps its data and how much it accepts.

    `database_url` and `blob_url` default to a SQLite file and a blob folder inside
    `state_dir` (IMMP_STATE_DIR), so `immp serve --state-dir DIR` needs nothing else.
    """

    model_config = SettingsConfigDict(env_prefix="IMMP_", extra="ignore")

    state_dir: Path = Path(".immp")
    database_url: str | None = None
    blob_url: str | None = None
    max_upload_bytes: int = Field(default=64 * 1024 * 1024, gt=0)
    # Bodies that are not uploads (/plan, /merge-jobs JSON): 256 scenes fit in ~6 MB.
    max_json_body_bytes: int = Field(default=8 * 1024 * 1024, gt=0)
    # Queued + running merge jobs one token may have at a time.
    max_active_jobs_per_token: int = Field(default=4, gt=0)
    # Checkpoints one non-admin token may register per theta_0, component and domain: a
    # pool's slot holds a few selections and epoch snapshots, so more are near-duplicates
    # that would crowd every `pool_filter` merge over the domain (429 checkpoint_quota).
    max_checkpoints_per_domain: int = Field(default=16, gt=0)
    # Wall-clock seconds a merge job may run (per attempt) before it fails job_time_limit.
    max_job_seconds: float = Field(default=3600.0, gt=0)
    # A body still arriving after this long is answered 408 (slow-client protection).
    body_timeout_seconds: float = Field(default=60.0, gt=0)
    # The largest backbone a checkpoint's config may describe, checked before it is built.
    max_model_width: int = Field(default=ModelLimits.max_width, gt=0)
    max_model_depth: int = Field(default=ModelLimits.max_depth, gt=0)
    # Intra-op torch threads of this process, set when /plan's forward thread starts (torch
    # has one setting per process; merge jobs run in their own processes). One thread
    # plans small batches fastest: measured in benchmarks/bench_plan.py.
    plan_threads: int = Field(default=1, gt=0)
    mode: Mode = Mode.DEV
    # A running job's owner renews its lease every few seconds; a job whose lease ran out
    # (its server or worker died) is retaken by any replica.
    job_lease_seconds: float = Field(default=60.0, gt=0)
    # The blob sweep leaves unreferenced blobs younger than this: another replica's upload
    # or job result may be between writing its blob and its row.
    blob_sweep_grace_seconds: float = Field(default=3600.0, ge=0)
    job_executor: ExecutorKind = ExecutorKind.LOCAL
    # The Ray cluster's head (host:port of its GCS); this process joins it as a driver, so
    # its machine must be a node of the cluster (`ray start --address ... --num-cpus 0`).
    ray_address: str | None = None
    # What one merge job's Ray task declares; a job with `gpu: true` also declares one GPU.
    ray_job_cpus: float = Field(default=1.0, gt=0)
    # Jobs this replica keeps on the cluster at once (running or waiting for resources).
    ray_max_jobs: int = Field(default=4, gt=0)
    # An admin token accepted from the environment (compose files, first boot); stored hashed.
    bootstrap_admin_token: SecretStr | None = None

    @model_validator(mode="after")
    def _fill_defaults(self) -> Settings:
        state_dir = self.state_dir.expanduser().absolute()
        self.state_dir = state_dir
        if self.database_url is None:
            self.database_url = self._default_db_url()
        if self.blob_url is None:
            self.blob_url = f"file://{state_dir / 'blobs'}"
        return self

    @property
    def db_url(self) -> str:
        assert self.database_url is not None  # filled by the validator
        return self.database_url

    @property
    def blobs_url(self) -> str:
        assert self.blob_url is not None  # filled by the validator
        return self.blob_url

    @property
    def model_limits(self) -> ModelLimits:
        return ModelLimits(max_width=self.max_model_width, max_depth=self.max_model_depth)

    @property
    def upgrade_command(self) -> str:
        """The exact command that brings this configuration's database to the latest schema."""
        if self.db_url == self._default_db_url():
            return f"immp db upgrade --state-dir {self.state_dir}"
        shown = make_url(self.db_url).render_as_string(hide_password=True)
        return f"IMMP_DATABASE_URL='{shown}' immp db upgrade"

    def _default_db_url(self) -> str:
        return f"sqlite:///{self.state_dir / 'immp.db'}"

    def check_production(self) -> None:
        """In production mode, refuse the placeholder secrets of examples and compose files."""
        if self.mode is not Mode.PRODUCTION:
            return
        password = urlsplit(self.db_url).password
        if password is not None and password.lower() in PLACEHOLDER_SECRETS:
            raise InsecureSettingsError(
                "IMMP_DATABASE_URL uses a placeholder password; set a real one in production"
            )
        if self.bootstrap_admin_token is not None:
            token = self.bootstrap_admin_token.get_secret_value()
            if token.lower() in PLACEHOLDER_SECRETS or len(token) < MIN_PRODUCTION_TOKEN_LENGTH:
                raise InsecureSettingsError(
                    "IMMP_BOOTSTRAP_ADMIN_TOKEN is a placeholder or shorter than "
                    f"{MIN_PRODUCTION_TOKEN_LENGTH} characters; use `immp token create --admin`"
                )
