"""The stack's error hierarchy, translated once at each boundary::

StackError
├── ConfigError          a config file, override or flag is invalid
└── BusError             the transport failed
    └── QueryError       a request got no usable answer
        ├── QueryTimeout     nobody answered before the deadline
        ├── NoReply          the query finished with no reply at all
        │                    (no queryable, or the server died mid-query)
        ├── QueryRejected    the server answered with an error reply
        └── BadReply         the reply did not decode as the expected model

schemas.codec.DecodeError (a ValueError) is raised for payloads that do
not decode; the bus logs, counts and drops those on subscriptions.
"""

from __future__ import annotations

from schemas.codec import DecodeError

__all__ = [
    "BadReply",
    "BusError",
    "ConfigError",
    "DecodeError",
    "NoReply",
    "QueryError",
    "QueryRejected",
    "QueryTimeout",
    "StackError",
]


class StackError(Exception):
    """Base of every error the stack raises on purpose."""


class ConfigError(StackError):
    """Invalid configuration; services exit with status 2."""


class BusError(StackError):
    """The transport failed."""


class QueryError(BusError):
    """A request got no usable answer. ``key`` is the queried key."""

    def __init__(self, message: str, *, key: str = "") -> None:
        super().__init__(message)
        self.key = key


class QueryTimeout(QueryError):
    """Nobody answered before the deadline."""


class NoReply(QueryError):
    """The query finished with no reply (no server, or it died)."""


class QueryRejected(QueryError):
    """The server answered with an error; ``kind`` and ``reason`` say why."""

    def __init__(self, message: str, *, key: str = "", kind: str, reason: str) -> None:
        super().__init__(message, key=key)
        self.kind = kind
        self.reason = reason


class BadReply(QueryError):
    """The reply did not decode as the expected model."""
