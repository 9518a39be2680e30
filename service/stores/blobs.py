"""Content-addressed blob stores: a blob's key is the sha256 of its bytes, nothing else."""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import unquote, urlsplit

from service.errors import InvalidInputError
from service.stores.permissions import OWNER_ONLY_DIR, OWNER_ONLY_FILE

SHA256_KEY = re.compile(r"[0-9a-f]{64}")
TEMP_PREFIX = ".tmp-"


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class BlobStore(ABC):
    """Immutable blobs by sha256 key. `put` is atomic and idempotent."""

    @abstractmethod
    def put(self, data: bytes) -> str:
        """Store `data` (once, however often it is put) and return its key."""

    @abstractmethod
    def get(self, key: str) -> bytes: ...

    @abstractmethod
    def exists(self, key: str) -> bool: ...

    @abstractmethod
    def delete(self, key: str) -> None:
        """Remove the blob; a missing blob is not an error."""

    @abstractmethod
    def keys(self) -> Iterator[str]: ...

    @abstractmethod
    def sweep(self, keep: set[str], grace_seconds: float) -> list[str]:
        """Delete unfinished writes and blobs not in `keep`, of those untouched for
        `grace_seconds` (younger ones may belong to a row being written); return what went."""

    @abstractmethod
    def check_writable(self) -> None:
        """Raise OSError unless a blob could be written now."""


def check_key(key: str) -> str:
    # Keys are the only thing that becomes a path, so they must be bare hex digests.
    if not SHA256_KEY.fullmatch(key):
        raise InvalidInputError(f"not a blob key: {key!r}", code="invalid_blob_key")
    return key


class FileBlobStore(BlobStore):
    """Blobs as files `<root>/<key[:2]>/<key>`, written via fsynced temp file + rename."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def _path(self, key: str) -> Path:
        check_key(key)
        return self.root / key[:2] / key

    def put(self, data: bytes) -> str:
        key = sha256_hex(data)
        path = self._path(key)
        if path.exists():
            # A fresh put of old bytes: the sweep's grace period starts again for them.
            os.utime(path)
            return key
        path.parent.mkdir(mode=OWNER_ONLY_DIR, parents=True, exist_ok=True)
        temp = path.parent / f"{TEMP_PREFIX}{secrets.token_hex(8)}"
        try:
            # Uploaded targets and checkpoints: readable by the service's user only.
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, OWNER_ONLY_FILE)
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temp, path)
        except BaseException:
            temp.unlink(missing_ok=True)
            raise
        _fsync_dir(path.parent)
        return key

    def get(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, key: str) -> None:
        path = self._path(key)
        path.unlink(missing_ok=True)
        _fsync_dir(path.parent)

    def keys(self) -> Iterator[str]:
        if not self.root.is_dir():
            return
        for path in sorted(self.root.glob("??/*")):
            if SHA256_KEY.fullmatch(path.name) and path.parent.name == path.name[:2]:
                yield path.name

    def sweep(self, keep: set[str], grace_seconds: float) -> list[str]:
        removed: list[str] = []
        if not self.root.is_dir():
            return removed
        cutoff = time.time() - grace_seconds
        for path in sorted(self.root.rglob("*")):
            if not path.is_file() or path.stat().st_mtime > cutoff:
                continue
            is_blob = SHA256_KEY.fullmatch(path.name) and path.parent.name == path.name[:2]
            if path.name.startswith(TEMP_PREFIX) or (is_blob and path.name not in keep):
                path.unlink()
                removed.append(str(path.relative_to(self.root)))
        return removed

    def check_writable(self) -> None:
        self.root.mkdir(mode=OWNER_ONLY_DIR, parents=True, exist_ok=True)
        probe = self.root / f"{TEMP_PREFIX}probe-{secrets.token_hex(4)}"
        probe.write_bytes(b"")
        probe.unlink()


def _fsync_dir(directory: Path) -> None:
    # The rename or unlink is durable only once the directory entry itself is on disk.
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _file_store(url: str) -> BlobStore:
    parts = urlsplit(url)
    if parts.netloc not in ("", "localhost"):
        raise InvalidInputError(
            f"file blob URL must name a local path: {url}", code="invalid_settings"
        )
    return FileBlobStore(Path(unquote(parts.path)))


BLOB_STORES: dict[str, Callable[[str], BlobStore]] = {"file": _file_store}


def blob_store_for_url(url: str) -> BlobStore:
    """The blob store for `url` by scheme (`file:///abs/path` today)."""
    scheme = urlsplit(url).scheme
    if scheme not in BLOB_STORES:
        known = ", ".join(sorted(BLOB_STORES))
        raise InvalidInputError(
            f"no blob store for scheme '{scheme}' in {url!r} (known: {known})",
            code="invalid_settings",
        )
    return BLOB_STORES[scheme](url)
