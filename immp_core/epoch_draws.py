"""Which training samples each pre-merging epoch sees: a fresh seeded draw per epoch.

A source trains for `epochs` x `per_part` samples (the pool budget), and every epoch
draws its `per_part` anew, without replacement, from the source's whole train split:
the same cost as one fixed subset trained on again and again, but the epochs see up to
all of the split instead of the same few thousand windows, so a longer budget keeps
learning instead of overfitting that subset (README, "Pre-merging").

A train set may concatenate several parts (Domain Generalization pools every source):
each part gets its own draw, and a part's draw depends only on the seed, the stage,
the epoch and the part's size, so the pooled set of an epoch is exactly the union of
what each source trained on in that epoch of the pool.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from immp_core.errors import InvalidParameterError


@dataclass(frozen=True)
class EpochDraws:
    part_sizes: tuple[int, ...]  # lengths of the concatenated parts, in order
    per_part: int | None  # samples each epoch draws from each part; None: all of it
    seed: int  # the pool's seed: the draws are the pool's, whoever trains on them

    def __post_init__(self) -> None:
        if self.per_part is not None and self.per_part < 1:
            raise InvalidParameterError(
                f"samples per epoch must be at least 1, not {self.per_part}"
            )

    @classmethod
    def of(cls, sizes: Sequence[int], per_part: int | None, seed: int) -> EpochDraws:
        return cls(tuple(int(size) for size in sizes), per_part, seed)

    def indices(self, stage: int, epoch: int) -> np.ndarray:
        """Sorted indices into the concatenated set for epoch `epoch` of stage `stage`."""
        chunks, offset = [], 0
        for size in self.part_sizes:
            chunks.append(offset + self._draw(size, stage, epoch))
            offset += size
        return np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.int64)

    def _draw(self, size: int, stage: int, epoch: int) -> np.ndarray:
        if self.per_part is None or self.per_part >= size:
            return np.arange(size, dtype=np.int64)
        picker = np.random.default_rng([self.seed, 3, stage, epoch])
        return np.sort(picker.choice(size, self.per_part, replace=False)).astype(np.int64)
