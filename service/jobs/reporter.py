"""What a worker tells the database about its job: progress, loss, log, heartbeat, cancel."""

from __future__ import annotations

import math
import os
import threading
import time
from datetime import UTC, datetime

from service.stores.metadata import MetadataStore
from service.stores.records import JobStatus

# Progress and loss reach the database at most this often; a merge step is far shorter.
WRITE_INTERVAL_S = 0.5
# Beats continue while no step reports (loading data, evaluating), so a quiet job looks alive.
HEARTBEAT_INTERVAL_S = 2.0
PARENT_CHECK_INTERVAL_S = 0.25
LOG_LINES_KEPT = 200


def now() -> datetime:
    return datetime.now(UTC)


class JobReporter:
    """Throttled progress writes, a bounded log, a heartbeat thread and the cancel flag.

    The worker exits on its own when the server that spawned it dies (its parent pid
    changes), so a restarted server never races an orphan over the same job.
    """

    def __init__(self, store: MetadataStore, job_id: str, parent_pid: int) -> None:
        self.store = store
        self.job_id = job_id
        self.parent_pid = parent_pid
        self.lines = store.get_job(job_id).log.splitlines()
        self.fraction = 0.0
        self.loss: float | None = None
        self._last_write = 0.0
        self._last_status_check = 0.0
        self._cancelled = False
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)

    def __enter__(self) -> JobReporter:
        self._beat.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._beat.join(timeout=5)

    def _heartbeat(self) -> None:
        last_beat = time.monotonic()
        while not self._stop.wait(PARENT_CHECK_INTERVAL_S):
            self.check_parent()
            if time.monotonic() - last_beat >= HEARTBEAT_INTERVAL_S:
                last_beat = time.monotonic()
                self.store.update_job(self.job_id, heartbeat_at=now())

    def check_parent(self) -> None:
        """Exit at once if the server that spawned this worker is gone.

        Its successor re-runs or fails the job and sweeps unreferenced blobs at startup,
        so an orphan must neither write rows nor blobs after that.
        """
        if os.getppid() != self.parent_pid:
            os._exit(3)

    def log(self, message: str) -> None:
        stamp = now().strftime("%H:%M:%S")
        self.lines.append(f"{stamp} {message}")
        del self.lines[:-LOG_LINES_KEPT]
        self.flush()

    def progress(self, fraction: float, loss: float | None) -> None:
        self.fraction = max(0.0, min(1.0, fraction))
        if loss is not None and math.isfinite(loss):
            self.loss = loss
        if time.monotonic() - self._last_write >= WRITE_INTERVAL_S:
            self.flush()

    def flush(self) -> None:
        self._last_write = time.monotonic()
        self.store.update_job(
            self.job_id,
            progress=self.fraction,
            current_loss=self.loss,
            log="\n".join(self.lines),
            heartbeat_at=now(),
        )

    def should_stop(self) -> bool:
        """True once the job is marked cancelled (read at most every WRITE_INTERVAL_S)."""
        if not self._cancelled and time.monotonic() - self._last_status_check >= WRITE_INTERVAL_S:
            self._last_status_check = time.monotonic()
            self._cancelled = self.store.get_job(self.job_id).status is JobStatus.CANCELLED
        return self._cancelled
