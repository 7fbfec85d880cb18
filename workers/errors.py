"""The one exception root of paampc.

Every error the product raises on purpose derives from :class:`PaampcError`. Errors carry their
context as attributes so the edges (HTTP, CLI) can render them without parsing messages.
"""

from __future__ import annotations


def _rebuild(cls: type[PaampcError], args: tuple, state: dict) -> PaampcError:
    err = cls.__new__(cls)
    Exception.__init__(err, *args)
    err.__dict__.update(state)
    return err


class PaampcError(Exception):
    """Root of every deliberate paampc error."""

    retryable: bool = False
    """Whether repeating the same operation may succeed (a lost worker, a busy store)."""

    def __reduce__(self):
        # subclasses take their context as constructor arguments, not the message, so the
        # default pickling (cls(*args)) would fail when Ray ships an error back from a worker
        return _rebuild, (type(self), self.args, self.__dict__)


class InvalidInputError(PaampcError, ValueError):
    """An input failed validation.

    Attributes:
        field: dotted name of the offending input (``"x0"``, ``"theta.M"``).
        reason: why it was rejected, in words a user can act on.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class UnknownSystemError(InvalidInputError):
    """A system name that is not registered."""

    def __init__(self, name: str, known: list[str]) -> None:
        super().__init__("system", f"unknown system {name!r}; known systems: {', '.join(known)}")
        self.name = name
        self.known = known


class SystemRegistrationError(PaampcError):
    """A system plugin that is incomplete or inconsistent, found when the registry loads.

    Attributes:
        name: the entry point's name; problems: what is missing or wrong, one item each.
    """

    def __init__(self, name: str, problems: list[str]) -> None:
        super().__init__(f"system {name!r} cannot be registered: {'; '.join(problems)}")
        self.name = name
        self.problems = problems


class DatasetError(PaampcError):
    """A dataset directory or shard is inconsistent with what was asked of it.

    Attributes:
        path: the dataset root or shard concerned.
    """

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


class StoreFullError(PaampcError):
    """A file could not be written because its filesystem is full (ENOSPC) or the writer's quota
    is spent (EDQUOT); nothing of it was left in place. Freeing space makes the same write pass.

    Attributes:
        path: what was being written; reason: the operating system's words.
    """

    retryable = True

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"no space to write {path}: {reason}")
        self.path = path
        self.reason = reason


class ShardTaskError(PaampcError):
    """A shard task died for a reason outside the samples (worker lost, store unwritable)."""

    retryable = True

    def __init__(self, shard_id: str, reason: str) -> None:
        super().__init__(f"shard {shard_id}: {reason}")
        self.shard_id = shard_id
        self.reason = reason


class NotFoundError(PaampcError):
    """An id that names nothing.

    Attributes:
        kind: what was looked up (``"job"``, ``"dataset"``, ``"shard"``).
        id: the id as given.
    """

    def __init__(self, kind: str, id: str) -> None:
        super().__init__(f"{kind} {id!r} not found")
        self.kind = kind
        self.id = id


class ConflictError(PaampcError):
    """A request that contradicts the current state (cancelling a finished job, reusing an
    idempotency key with another body).

    Attributes:
        kind, id: the object concerned; state: its current state; reason: the conflict.
    """

    def __init__(self, kind: str, id: str, state: str, reason: str) -> None:
        super().__init__(f"{kind} {id!r} is {state}: {reason}")
        self.kind = kind
        self.id = id
        self.state = state
        self.reason = reason


class AuthenticationError(PaampcError):
    """No valid credentials (HTTP 401)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class PermissionDeniedError(PaampcError):
    """Valid credentials without the right to do this (HTTP 403).

    Attributes:
        scope: the credential's scope; reason: what it may not do.
    """

    def __init__(self, scope: str, reason: str) -> None:
        super().__init__(f"{scope} token: {reason}")
        self.scope = scope
        self.reason = reason


class ServiceUnavailableError(PaampcError):
    """A service paampc talks to did not answer: the connection was refused, the name did not
    resolve, or no answer came in time.

    Attributes:
        service: what was asked (``"tuning service"``, ``"database"``, ``"Ray cluster"``);
        url: where, without a password; reason: the transport's own words.
    """

    retryable = True  # a service that is restarting answers again

    def __init__(self, service: str, url: str, reason: str) -> None:
        super().__init__(f"{service} at {url} is unreachable: {reason}")
        self.service = service
        self.url = url
        self.reason = reason


class ServiceBusyError(PaampcError):
    """The service has as much of some work queued as it takes: asked again after
    ``retry_after_s`` it may have room (HTTP 503 with Retry-After).

    Attributes:
        what: the work that is queued (``"suggestion computations"``); limit: how many may
        wait; retry_after_s: seconds to wait before asking again.
    """

    retryable = True

    def __init__(self, what: str, limit: int, retry_after_s: int) -> None:
        super().__init__(f"the service is busy: {limit} {what} are queued already; retry in {retry_after_s} s")
        self.what = what
        self.limit = limit
        self.retry_after_s = retry_after_s
