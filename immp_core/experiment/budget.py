"""How much training an experiment spends where: one record, written next to the results."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from immp_core.models.registry import architecture_class

# The pool is built once per target under this seed: theta_0 and each source's subset.
POOL_SEED = 0
POOL_COMPOSITIONS = ("best_ade", "all_metrics", "all_metrics_epochs")
# Checkpoints of an earlier stage (GameTheoretic forecaster) the merges use, the paper's
# Table 3: "best_ade" is (P), intermediate epochs of the planner only (the forecaster
# contributes its best-ADE checkpoint per source); "best_ade_epochs" is (F,P), the
# forecaster's intermediate epochs too (its suppl.: forecaster best ADE + every C-th).
FORECASTER_POOLS = ("best_ade", "best_ade_epochs")


@dataclass(frozen=True)
class Budget:
    """Epochs, sample caps and batch size of every training in an experiment."""

    # 12 epochs x 6000 samples per source: 4x the 6 x 3000 behind the first tables, whose
    # source planners gained only 1-6 % over constant velocity on their own val data.
    pretrain_epochs: int = 12  # per stage, per source (the pool is built once per target)
    interval: int = 3  # every interval-th epoch joins the pool (see `pool_interval`)
    # Drawn afresh each epoch from the source's whole train split (`EpochDraws`), not one
    # fixed subset of 6000: at the same cost the sources' own val ADE kept improving to
    # the last epoch instead of turning up after a few (README, "Pre-merging").
    epoch_samples: int = 6000
    target_epochs: int = 30  # target-only training (best epoch on target val kept)
    merge_epochs: int = 40  # learned-merge weight epochs (early stopping on target val)
    # None: each backbone's paper rate (`Planner.merge_lr`: 1e-3 GameTheoretic and DIPP,
    # 1e-2 DTPP), not one rate for all and not a grid. One 1e-2 for every backbone made
    # the thor/gametheoretic module merge overshoot from its first epoch, so early
    # stopping kept the uniform weights (= Averaging, README ablations); at 1e-3 it moved
    # and was the best granularity on target val. A val grid would triple the merge cost
    # per seed and add a choice the paper does not make.
    merge_lr: float | None = None
    # Which IMMP weights a merge keeps (`merge.learned.KEEP_CHOICES`): "best" on target val
    # with early stopping, or "last", every epoch at the constant rate as Alg. 1 is written.
    merge_keep: str = "best"
    # Where IMMP's weights start (`merge.learned.INIT_CHOICES`): on the pool member best
    # on target val, so a merge kept at its best on val is never worse there than that
    # member, or "uniform", 1/|P| each as the reference code (Table 1's runs before
    # 16f48df). From the uniform start the merge was worse on target val than the best
    # member in several new-site jobs (README, "IMMP's start").
    merge_init: str = "best_member"
    finetune_epochs: int = 15  # IMMP + fine-tune and domain adaptation
    # None: each rate of `merge.finetune.FINETUNE_LRS` from the same start, the best on
    # target val kept, for IMMP + Finetune and Domain Adaptation alike.
    finetune_lr: float | None = None
    # A kept fine-tune runs again on target train + val at val's choices (merge/finetune.py).
    finetune_refit: bool = True
    # The share of a fine-tune's change judged on val and served (merge/finetune.py,
    # WiSE-FT); 1: the fine-tune itself (README, "The fine-tune's blend").
    finetune_blend: float = 1.0
    # Target only's run replayed from theta_0 on target train + val, up to the epoch val
    # chose (experiment/training_baselines.py): every row that trains on the target
    # then serves what it learned from train and val alike.
    target_refit: bool = True
    patience: int = 6
    batch_size: int = 128
    pool: str = "all_metrics_epochs"  # which checkpoints of the pool the merges use
    forecaster_pool: str = "best_ade_epochs"  # which forecaster checkpoints (GameTheoretic)

    def merge_params(self, method: str, architecture: str) -> dict[str, Any]:
        """The parameters `method` merges with at this budget for `architecture`.

        IMMP includes the fine-tune, so it is IMMP + Finetune; a caller wanting the merge
        alone sets `finetune_epochs` to 0. The service's merge jobs default to these.
        """
        params: dict[str, Any] = {"batch_size": self.batch_size}
        if method == "immp":
            params.update(
                granularity="module",
                epochs=self.merge_epochs,
                lr=self.merge_lr_for(architecture),
                keep=self.merge_keep,
                init=self.merge_init,
                patience=self.patience,
                finetune_epochs=self.finetune_epochs,
                finetune_lr=self.finetune_lr,
                finetune_refit=self.finetune_refit,
                finetune_blend=self.finetune_blend,
            )
        return params

    def merge_lr_for(self, architecture: str) -> float:
        """IMMP's weight learning rate: the budget's where it sets one, else the backbone's."""
        if self.merge_lr is not None:
            return self.merge_lr
        return architecture_class(architecture).merge_lr

    def pool_interval(self, architecture: str) -> int:
        """The budget's interval, or the backbone's own where it keeps more often.

        The paper's DTPP pool keeps every epoch (C = 1); GameTheoretic and DIPP keep every
        5th, which at this budget's few epochs would leave one interval member, so they
        keep the budget's.
        """
        return min(self.interval, architecture_class(architecture).checkpoint_interval)

    def pool_selections(self) -> tuple[str, ...] | None:
        """The selections the pool composition admits (None: all of them)."""
        if self.pool == "best_ade":
            return ("best_ade",)
        if self.pool == "all_metrics":
            return ("best_ade", "best_fde", "best_cr", "best_mr")
        return None

    def forecaster_selections(self) -> tuple[str, ...]:
        """The selections of earlier-stage (forecaster) checkpoints the merges use."""
        return ("best_ade",) if self.forecaster_pool == "best_ade" else ("best_ade", "epoch")
