"""Domain errors: each carries a stable code the service maps to an HTTP status."""

from __future__ import annotations


class ImmpError(Exception):
    """Base of every error the core raises on purpose."""

    code = "immp_error"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code


class DataFormatError(ImmpError):
    """A trajectory file that cannot be read: names the file, line and field."""

    code = "data_format"

    def __init__(
        self, message: str, *, file: str, line: int | None = None, field: str | None = None
    ) -> None:
        where = file if line is None else f"{file}:{line}"
        detail = f"{where}: {message}" if field is None else f"{where}: field '{field}': {message}"
        super().__init__(detail)
        self.file = file
        self.line = line
        self.field = field


class ImplausibleSpeedError(DataFormatError):
    """A table that parses, but whose agents move faster than people or robots can."""

    code = "implausible_speed"


class UnknownNameError(ImmpError):
    """A registry lookup (domain, architecture, merge method) that names nothing known."""

    code = "unknown_name"


class CheckpointError(ImmpError):
    """A checkpoint file that is not a valid, self-describing IMMP checkpoint."""

    code = "invalid_checkpoint"


class IncompatibleCheckpointsError(ImmpError):
    """Checkpoints that cannot be merged together (different theta_0 or architecture)."""

    code = "incompatible_checkpoints"


class InvalidParameterError(ImmpError):
    """A parameter value outside what its method or command accepts."""

    code = "invalid_parameter"


class OperationCancelledError(ImmpError):
    """Work stopped between steps because its caller asked it to (a cancelled job)."""

    code = "cancelled"


class DataNotFoundError(ImmpError):
    """The trajectory data folder is not where the configuration says it is."""

    code = "data_not_found"
