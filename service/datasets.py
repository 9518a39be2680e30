"""Target uploads: a CSV table cut in time into train / val / test sample sets."""

from __future__ import annotations

import math

from immp_core.data.domains import SPLITS
from immp_core.data.readers.table import read_table
from immp_core.data.sample_counts import count_split_samples
from service.errors import InvalidInputError, PayloadTooLargeError
from service.names import check_dataset_name, check_filename
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore
from service.stores.records import DatasetRecord, NewDataset


def register_dataset(
    store: MetadataStore,
    blobs: BlobStore,
    data: bytes,
    *,
    name: str,
    fps: float,
    filename: str | None,
    max_bytes: int,
    owner_id: str | None,
) -> DatasetRecord:
    """Parse and split the table first; store the CSV blob and the row only if all is well."""
    check_dataset_name(name)
    check_filename(filename)
    if not (math.isfinite(fps) and fps > 0):
        raise InvalidInputError(
            f"fps must be a positive finite number, got {fps}", code="invalid_fps"
        )
    if len(data) > max_bytes:
        raise PayloadTooLargeError(f"table is {len(data)} bytes, the limit is {max_bytes}")
    # Counted, not built: the cost grows with the rows, not with the frame span.
    counts = count_split_samples([read_table(data, fps, name)])
    # Merging learns on train, selects on val and reports on test: each needs samples.
    empty = [split for split in SPLITS if counts[split] == 0]
    if empty:
        raise InvalidInputError(
            f"the table gives no complete 8 + 12 step window in split(s) {', '.join(empty)} "
            f"(samples per split: {counts}); upload a longer recording",
            code="empty_split",
        )
    key = blobs.put(data)
    return store.add_dataset(
        NewDataset(name=name, fps=fps, sha256=key, splits=counts, owner_id=owner_id)
    )
