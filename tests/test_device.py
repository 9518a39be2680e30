"""`--device`: a device this machine cannot run on is refused up front, naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from immp_core.cli import main
from immp_core.device import resolve_device
from immp_core.errors import InvalidParameterError

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def test_default_and_cpu_resolve() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")


@no_cuda
def test_cuda_without_cuda_is_refused_with_the_reason() -> None:
    with pytest.raises(InvalidParameterError, match="CUDA is not available"):
        resolve_device("cuda")


@pytest.mark.parametrize("name", ["gpu", "mps"])
def test_unknown_or_unsupported_devices_are_refused(name: str) -> None:
    with pytest.raises(InvalidParameterError, match=f"device: '{name}'"):
        resolve_device(name)


@no_cuda
@pytest.mark.parametrize(
    "argv",
    [
        ["pretrain", "--arch", "dipp", "--domain", "thor", "--device", "cuda"],
        ["merge", "--method", "average", "--target", "thor", "--device", "cuda"],
    ],
)
def test_cli_refuses_cuda_before_any_work(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pool = ["--pool", str(tmp_path / "missing-pool")] if argv[0] == "merge" else []
    assert main([*argv, *pool, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "device: 'cuda'" in err and "CUDA is not available" in err
    assert not (tmp_path / "out").exists()
