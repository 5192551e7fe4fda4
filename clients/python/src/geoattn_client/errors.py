"""Typed errors: one exception class per thing a caller can do about it, each carrying the server's kind.

The server names every failure with a stable machine-readable `kind` (`non_finite`, `unknown_model`,
`overloaded`, ...): in the HTTP body `{"error": {"kind", "message"}}`, in the `geoattn-error-kind`
trailer of a gRPC status, and in `FrameResult.error` on streams. The class says what to do (fix the
input, retry later, fix the key); `kind` says exactly what happened; `status` / `code` keep the
transport's own answer for logs.
"""

from __future__ import annotations


class GeoattnError(Exception):
    """Any failure of a geoattn call.

    kind:    the server's error kind (`non_finite`, ...), or a client-side one (`connection`,
             `unexpected_response`) when the server could not say.
    message: the server's explanation.
    status:  the HTTP status, for calls over HTTP.
    code:    the gRPC status code name (`INVALID_ARGUMENT`), for calls over gRPC.
    """

    def __init__(self, kind: str, message: str, *, status: int | None = None, code: str | None = None) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message
        self.status = status
        self.code = code


class InvalidInputError(GeoattnError, ValueError):
    """The cloud or an option is wrong (malformed, empty, non-finite, unknown output, bad orientation):
    sending it again will fail again."""


class UnknownModelError(InvalidInputError):
    """No model of that name is served (see the server's `/v1/models`)."""


class TooLargeError(InvalidInputError):
    """The cloud, body or message is over a server limit (`--max-points`, `--max-body-bytes`,
    `--grpc-max-message-bytes`, `--grpc-max-stream-points`): split it or raise the limit."""


class AuthenticationError(GeoattnError, PermissionError):
    """The server wants an API key (`Client(..., api_key=...)`) and got none or a wrong one."""


class RetryableError(GeoattnError):
    """The server could not take the request now; the same request may succeed later."""


class OverloadedError(RetryableError):
    """A model queue is full, or the server holds as many points as it takes at once (`--max-points-in-flight`,
    `--grpc-stream-points-budget`) (HTTP 429, RESOURCE_EXHAUSTED): back off and retry."""


class NotReadyError(RetryableError):
    """The server is still loading its models."""


class RequestTimeoutError(RetryableError, TimeoutError):
    """The request ran past the server's `--request-timeout-s` (or the body arrived too slowly)."""


class ServerError(GeoattnError):
    """Inference failed inside the server: not the caller's fault."""


class TransportError(GeoattnError, ConnectionError):
    """The server could not be reached, or answered something that is not a geoattn answer."""


class UnsupportedError(GeoattnError):
    """The call needs something this transport does not offer (scanner streams need `grpc://`)."""


_BY_KIND: dict[str, type[GeoattnError]] = {
    "malformed_input": InvalidInputError,
    "wrong_shape": InvalidInputError,
    "empty_cloud": InvalidInputError,
    "non_finite": InvalidInputError,
    "unsupported_media_type": InvalidInputError,
    "invalid_parameter": InvalidInputError,
    "unknown_output": InvalidInputError,
    "output_unavailable": InvalidInputError,
    "unknown_model": UnknownModelError,
    "too_many_points": TooLargeError,
    "body_too_large": TooLargeError,
    "stream_points_exceeded": TooLargeError,
    "message_too_large": TooLargeError,
    "unauthorized": AuthenticationError,
    "overloaded": OverloadedError,
    "too_many_connections": OverloadedError,
    "not_ready": NotReadyError,
    "timeout": RequestTimeoutError,
    "client_timeout": RequestTimeoutError,
    "body_timeout": RequestTimeoutError,
    "reader_stalled": RequestTimeoutError,
    # The server's name for a request whose client left or whose deadline passed; no caller should see it, one
    # that does (through a proxy that kept waiting) may send the request again.
    "cancelled": RetryableError,
    "inference": ServerError,
    "internal": ServerError,
    "connection": TransportError,
    "unexpected_response": TransportError,
    "unsupported": UnsupportedError,
}

# When the server gave no kind (a proxy answered, or the transport refused before geoattn's code ran):
# the kind the status stands for.
_KIND_OF_HTTP_STATUS = {
    400: "invalid_parameter", 401: "unauthorized", 404: "unknown_model", 408: "body_timeout",
    413: "body_too_large", 415: "unsupported_media_type", 422: "invalid_parameter", 429: "overloaded",
    503: "not_ready", 504: "timeout",
}
_KIND_OF_GRPC_CODE = {
    "INVALID_ARGUMENT": "invalid_parameter", "NOT_FOUND": "unknown_model", "UNAUTHENTICATED": "unauthorized",
    "RESOURCE_EXHAUSTED": "overloaded", "OUT_OF_RANGE": "message_too_large", "UNAVAILABLE": "connection",
    "DEADLINE_EXCEEDED": "timeout", "INTERNAL": "internal",
}


def error_for(kind: str | None, message: str, *, status: int | None = None, code: str | None = None) -> GeoattnError:
    """The typed exception for a server answer; the kind is guessed from the status only when missing."""
    if not kind:
        if status is not None:
            kind = _KIND_OF_HTTP_STATUS.get(status, "internal" if status >= 500 else "unexpected_response")
        elif code is not None:
            kind = _KIND_OF_GRPC_CODE.get(code, "internal")
        else:
            kind = "unexpected_response"
    cls = _BY_KIND.get(kind)
    if cls is None:
        # A kind newer than this client: still typed by what the transport says.
        cls = _BY_KIND.get(_KIND_OF_HTTP_STATUS.get(status or 0, "") or _KIND_OF_GRPC_CODE.get(code or "", ""),
                           GeoattnError)
    return cls(kind, message, status=status, code=code)
