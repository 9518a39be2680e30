"""Where tensors run: CUDA when the machine has it, else the CPU."""

from __future__ import annotations

import torch

from immp_core.errors import InvalidParameterError


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """`device` as given, or the default: the first CUDA device if available, else the CPU.

    A named device that this machine cannot run on is refused here, with the reason,
    rather than deep inside the first tensor copy.
    """
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError as exc:
        raise InvalidParameterError(f"device: '{device}' is not a device name ({exc})") from exc
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise InvalidParameterError(
                f"device: '{device}' asked for, but CUDA is not available on this machine "
                f"(torch {torch.__version__}); use --device cpu"
            )
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise InvalidParameterError(
                f"device: '{device}' asked for, but this machine has "
                f"{torch.cuda.device_count()} CUDA device(s)"
            )
    elif resolved.type != "cpu":
        raise InvalidParameterError(f"device: '{device}' is not supported (cpu or cuda)")
    return resolved
