"""An exponential moving average of a stage's trained weights (Polyak averaging).

After the t-th optimiser step the average of a weight is

    sum_{s<=t} (1 - d) d^(t-s) theta_s / (1 - d^t),

the steps' weights, recent ones counting most, normalised by the mass they hold (as
Adam corrects its moments), so the first epochs' averages are of trained weights, not
pulled back to theta_0. A decay d spans about 1 / (1 - d) steps: 0.995 about 200, a few
epochs of the experiment budget's 47 batches.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager

import torch

from immp_core.errors import InvalidParameterError


def check_decay(decay: float) -> None:
    """Refuse a decay outside (0, 1), where no average is defined."""
    if not 0.0 < decay < 1.0:
        raise InvalidParameterError(f"ema_decay must lie strictly between 0 and 1, not {decay}")


class WeightAverage:
    """The running average of the `names` parameters of `model`, updated per step."""

    def __init__(self, model: torch.nn.Module, names: Iterable[str], decay: float) -> None:
        check_decay(decay)
        wanted = set(names)
        self.params = [p for name, p in model.named_parameters() if name in wanted]
        # The unnormalised sum starts at zero: theta_0 itself holds no weight.
        self.sums = [torch.zeros_like(p) for p in self.params]
        self.decay = decay
        self.steps = 0

    def update(self) -> None:
        """Fold the parameters' current values in (call after every optimiser step)."""
        self.steps += 1
        with torch.no_grad():
            for total, param in zip(self.sums, self.params, strict=True):
                total.lerp_(param, 1.0 - self.decay)

    def averages(self) -> list[torch.Tensor]:
        """The normalised averages, in the parameters' order (the parameters before any step)."""
        if self.steps == 0:
            return [p.detach().clone() for p in self.params]
        mass = 1.0 - self.decay**self.steps
        return [total / mass for total in self.sums]

    @contextmanager
    def applied(self) -> Iterator[None]:
        """The model holds the averages inside the block and its trained weights after it."""
        trained = [p.detach().clone() for p in self.params]
        self._load(self.averages())
        try:
            yield
        finally:
            self._load(trained)

    def load_into_model(self) -> None:
        """Leave the averages in the model for good (a stage ends on its average)."""
        self._load(self.averages())

    def _load(self, values: list[torch.Tensor]) -> None:
        with torch.no_grad():
            for param, value in zip(self.params, values, strict=True):
                param.copy_(value)
