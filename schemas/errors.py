"""The error reply of a failed query."""

from __future__ import annotations

from pydantic import Field

from schemas.base import Message, WireEnum

__all__ = ["FailureKind", "QueryFailure"]


class FailureKind(WireEnum):
    """Why a queryable could not answer."""

    BAD_REQUEST = "bad_request"  # the request did not decode or validate
    HANDLER_ERROR = "handler_error"  # the handler raised
    OVERLOADED = "overloaded"  # the server's backlog is full
    SHUTTING_DOWN = "shutting_down"


class QueryFailure(Message):
    """Payload of ``reply_err``: a typed reason the caller can show."""

    SCHEMA = "QueryFailure"

    kind: FailureKind
    reason: str = Field(max_length=2000)
