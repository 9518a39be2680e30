"""Service errors and the one table that maps every stable error code to an HTTP status."""

from __future__ import annotations

from immp_core.errors import ImmpError


class ServiceError(ImmpError):
    """An error raised by the service layer; `code` picks the status in ERROR_STATUS."""

    code = "service_error"


class NotFoundError(ServiceError):
    code = "not_found"


class InvalidInputError(ServiceError):
    code = "invalid_input"


class InvalidFieldError(InvalidInputError):
    """A request field with a value the service refuses; the problem names it in `field`."""

    code = "invalid_parameter"

    def __init__(self, message: str, *, field: str, code: str | None = None) -> None:
        super().__init__(message, code=code)
        self.field = field


class ConflictError(ServiceError):
    code = "conflict"


class PayloadTooLargeError(ServiceError):
    code = "payload_too_large"


class QuotaExceededError(ServiceError):
    code = "quota_exceeded"


class JobTimeLimitError(ServiceError):
    code = "job_time_limit"


class BodyTimeoutError(ServiceError):
    code = "body_timeout"


class AuthError(ServiceError):
    """Missing or unknown bearer token (401); insufficient role is code `forbidden` (403)."""

    code = "invalid_token"


class SchemaOutOfDateError(ServiceError):
    code = "schema_out_of_date"


class InsecureSettingsError(ServiceError):
    code = "insecure_settings"


ERROR_STATUS: dict[str, int] = {
    # request shape
    "malformed_body": 400,
    "invalid_cursor": 400,
    "invalid_sort": 422,
    "validation_error": 422,
    "invalid_metadata": 422,
    "invalid_name": 422,
    "invalid_filename": 422,
    "invalid_fps": 422,
    "invalid_parameter": 422,
    "payload_too_large": 413,
    "body_timeout": 408,
    "pickle_refused": 415,
    # checkpoints (core codes included)
    "invalid_checkpoint": 422,
    "unknown_name": 422,
    "unknown_architecture": 422,
    "metadata_mismatch": 422,
    "unknown_theta0": 422,
    "theta0_mismatch": 422,
    "incompatible_checkpoints": 422,
    "checkpoint_in_use": 409,
    # datasets
    "data_format": 422,
    "implausible_speed": 422,
    "empty_split": 422,
    # lookups
    "not_found": 404,
    "route_not_found": 404,
    "checkpoint_not_found": 404,
    "dataset_not_found": 404,
    "model_not_found": 404,
    "job_not_found": 404,
    "architecture_not_found": 404,
    "merge_method_not_found": 404,
    # named models
    "invalid_model_ref": 422,
    "model_name_not_found": 404,
    "model_version_not_found": 404,
    "alias_not_found": 404,
    "model_already_named": 409,
    "model_name_busy": 409,
    "method_not_allowed": 405,
    "conflict": 409,
    "quota_exceeded": 429,
    "checkpoint_quota": 429,
    # auth
    "missing_token": 401,
    "invalid_token": 401,
    "forbidden": 403,
    # server side
    "schema_out_of_date": 503,
    "not_ready": 503,
    "invalid_settings": 500,
    "invalid_blob_key": 500,
    "insecure_settings": 500,
    "internal_error": 500,
}


def status_for(code: str) -> int:
    """HTTP status of an error code.

    Domain errors are raised on purpose about what a request sent, so a code the core adds
    later and this table does not list yet still answers 422, never a 500.
    """
    return ERROR_STATUS.get(code, 422)
