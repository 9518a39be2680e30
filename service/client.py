"""`ZooClient`: the service's HTTP API from Python, as a user's script or a robot uses it.

It speaks only HTTP (httpx) and reads checkpoint headers with the core; it never touches
the service's stores, so it works against any server. Every answer the server refuses
raises `ZooError` with the problem's stable `code`.

    from service.client import ZooClient

    with ZooClient("http://127.0.0.1:8000", token) as zoo:
        zoo.push_pool("pools/gt/")
        dataset = zoo.upload_dataset("lobby.csv", name="lobby", fps=2.5)
        job = zoo.watch_job(zoo.submit_job(architecture="gametheoretic",
                                           target_dataset_id=dataset["id"],
                                           pool_filter={})["id"])
        print(zoo.card(job["model_id"], markdown=True))
        plans = zoo.plan(job["model_id"], scenes)["plans"]
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

from immp_core.checkpoints import CheckpointHeader, read_header
from immp_core.errors import ImmpError
from immp_core.pool import read_manifest

TERMINAL = ("succeeded", "failed", "cancelled")
DEFAULT_TIMEOUT_S = 120.0


class ZooError(ImmpError):
    """A request the server refused (its problem `code`) or could not be reached."""

    def __init__(self, message: str, *, code: str, status: int | None = None) -> None:
        super().__init__(message, code=code)
        self.status = status


def checkpoint_metadata(header: CheckpointHeader) -> dict[str, Any]:
    """The `metadata` field of `POST /checkpoints` for a checkpoint file's header."""
    meta = header.meta
    return {
        "architecture": header.architecture,
        "component": meta.component,
        "domain": meta.domain,
        "selection": meta.selection,
        "epoch": meta.epoch,
        "metrics": meta.metrics,
        "theta0_sha256": meta.theta0_sha256,
    }


def pool_files(pool_dir: Path) -> list[Path]:
    """The pool's files, theta_0 first (members need their theta_0 registered)."""
    entries = read_manifest(pool_dir)["entries"]
    ordered = sorted(entries, key=lambda entry: entry["selection"] != "init")
    return [pool_dir / entry["path"] for entry in ordered]


class ZooClient:
    def __init__(
        self, url: str, token: str, *, timeout: float = DEFAULT_TIMEOUT_S, progress: bool = True
    ) -> None:
        self.progress = progress
        self.http = httpx.Client(
            base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=timeout
        )

    def __enter__(self) -> ZooClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self.http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ZooError(
                f"{method} {self.http.base_url}{path}: {exc}", code="unreachable"
            ) from exc
        if response.is_error:
            try:
                problem = response.json()
            except ValueError:
                problem = {}
            code = str(problem.get("code", "http_error"))
            detail = problem.get("detail", response.text)
            raise ZooError(
                f"{method} {path}: {response.status_code} {detail}",
                code=code,
                status=response.status_code,
            )
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self._send(method, path, **kwargs).json()

    # listings
    def pages(self, path: str, **params: Any) -> Iterator[dict[str, Any]]:
        """Every item of a listing (`/checkpoints`, `/datasets`, `/models`, `/merge-jobs`)."""
        cursor: str | None = None
        while True:
            query = {**params, **({"cursor": cursor} if cursor else {})}
            page = self._json("GET", path, params=query)
            yield from page["items"]
            cursor = page["next_cursor"]
            if cursor is None:
                return

    def checkpoints(self, **filters: Any) -> list[dict[str, Any]]:
        return list(self.pages("/checkpoints", limit=200, **filters))

    def datasets(self, **filters: Any) -> list[dict[str, Any]]:
        return list(self.pages("/datasets", limit=200, **filters))

    def models(self, **filters: Any) -> list[dict[str, Any]]:
        return list(self.pages("/models", limit=200, **filters))

    def jobs(self, **filters: Any) -> list[dict[str, Any]]:
        return list(self.pages("/merge-jobs", limit=200, **filters))

    # uploads
    def upload_checkpoint(self, path: str | Path) -> dict[str, Any]:
        """Register a checkpoint file (its metadata read from its own header)."""
        path = Path(path)
        data = path.read_bytes()
        metadata = json.dumps(checkpoint_metadata(read_header(data)))
        body: dict[str, Any] = self._json(
            "POST", "/checkpoints", files={"file": (path.name, data)}, data={"metadata": metadata}
        )
        return body

    def push_pool(self, pool_dir: str | Path) -> list[dict[str, Any]]:
        """Register every file of an `immp pretrain` pool, theta_0 first; known files are kept."""
        files = pool_files(Path(pool_dir))
        bar = tqdm(files, desc=f"push {pool_dir}", unit="file", disable=not self.progress)
        return [self.upload_checkpoint(path) for path in bar]

    def upload_dataset(self, table: str | Path | bytes, *, name: str, fps: float) -> dict[str, Any]:
        """Register a target recording: a CSV `frame,agent_id,x,y[,role]` (a path or its
        bytes) whose `frame` counts at `fps` readings per second (a frame rate, or 1 for
        timestamps in seconds); `agent_id` may be any label."""
        if isinstance(table, bytes):
            filename, data = f"{name}.csv", table
        else:
            filename, data = Path(table).name, Path(table).read_bytes()
        body: dict[str, Any] = self._json(
            "POST",
            "/datasets",
            files={"file": (filename, data)},
            data={"name": name, "fps": str(fps)},
        )
        return body

    # merge jobs
    def submit_job(self, **request: Any) -> dict[str, Any]:
        """`POST /merge-jobs` with the request's fields (see the API docs); `{id, status}`."""
        body: dict[str, Any] = self._json("POST", "/merge-jobs", json=request)
        return body

    def job(self, job_id: str) -> dict[str, Any]:
        body: dict[str, Any] = self._json("GET", f"/merge-jobs/{job_id}")
        return body

    def watch_job(self, job_id: str, *, poll_s: float = 0.5) -> dict[str, Any]:
        """Poll until the job ends (a progress bar with the current loss); its final row.

        A job that failed or was cancelled raises ZooError with code `job_failed` or
        `job_cancelled`.
        """
        with tqdm(total=100, desc=job_id, unit="%", disable=not self.progress) as bar:
            while True:
                job = self.job(job_id)
                bar.update(round(100 * job["progress"]) - bar.n)
                if job["current_loss"] is not None:
                    bar.set_postfix(status=job["status"], loss=f"{job['current_loss']:.4f}")
                if job["status"] in TERMINAL:
                    break
                time.sleep(poll_s)
        if job["status"] != "succeeded":
            raise ZooError(
                f"job {job_id} {job['status']}: {job['error']}", code=f"job_{job['status']}"
            )
        return job

    def cancel_job(self, job_id: str) -> dict[str, Any]:
        body: dict[str, Any] = self._json("POST", f"/merge-jobs/{job_id}/cancel")
        return body

    # models
    def model(self, ref: str) -> dict[str, Any]:
        """A model by id, `name@version`, `name@alias` or `name@latest`."""
        body: dict[str, Any] = self._json("GET", f"/models/{ref}")
        return body

    def card(self, ref: str, *, markdown: bool = False) -> Any:
        """The model card: a dict, or its Markdown text."""
        params = {"format": "markdown" if markdown else "json"}
        response = self._send("GET", f"/models/{ref}/card", params=params)
        return response.text if markdown else response.json()

    def name_model(self, model_id: str, name: str) -> dict[str, Any]:
        """Make the model the next version of `name`; `{name, version, ref, ...}`."""
        body: dict[str, Any] = self._json("PUT", f"/models/{model_id}/name", json={"name": name})
        return body

    def set_alias(self, name: str, alias: str, version: int) -> dict[str, Any]:
        body: dict[str, Any] = self._json(
            "PUT", f"/model-names/{name}/aliases/{alias}", json={"version": version}
        )
        return body

    def pull_model(self, ref: str, out: str | Path, *, file_format: str = "safetensors") -> Path:
        """Download the model as `safetensors` or `torchscript` into `out`; the path."""
        out = Path(out)
        with self.http.stream(
            "GET", f"/models/{ref}/export", params={"format": file_format}
        ) as response:
            if response.is_error:
                response.read()
                problem = response.json()
                raise ZooError(
                    f"GET /models/{ref}/export: {response.status_code} {problem.get('detail')}",
                    code=str(problem.get("code", "http_error")),
                    status=response.status_code,
                )
            partial = out.with_name(out.name + ".part")
            with open(partial, "wb") as handle:
                for chunk in response.iter_bytes():
                    handle.write(chunk)
            partial.replace(out)  # never a half-written file under the final name
        return out

    def plan(self, ref: str, scenes: list[dict[str, Any]]) -> dict[str, Any]:
        """`{model_id, plans}`: per scene 12 world-frame points (see `POST /plan`)."""
        body: dict[str, Any] = self._json("POST", "/plan", json={"model_id": ref, "scenes": scenes})
        return body
