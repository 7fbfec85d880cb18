"""The ``paampc`` command line: solve one OCP, synthesise a dataset, run the service.

Every command ends an error with one line ``paampc: error: ...`` on stderr and exit status 2
where it could not start (a bad argument, a missing or unreadable file, an unreachable service
or database), 1 where a run that started failed, 130 on Ctrl-C; ``PAAMPC_DEBUG=1`` shows the
traceback of an unexpected error as well.
"""

from __future__ import annotations

import os
import sys

from api.cli.campaign import cmd_campaign
from api.cli.checks import one_line
from api.cli.offline import cmd_robot_sim, cmd_solve, cmd_synth, cmd_train, cmd_training_view
from api.cli.parser import build_parser
from api.cli.service import cmd_serve, cmd_token, cmd_training_service
from workers.errors import (
    AuthenticationError,
    DatasetError,
    InvalidInputError,
    NotFoundError,
    PaampcError,
    PermissionDeniedError,
    ServiceUnavailableError,
)

_CANNOT_START = (
    InvalidInputError,
    DatasetError,
    NotFoundError,
    ServiceUnavailableError,
    AuthenticationError,
    PermissionDeniedError,
)
"""Errors that mean the command could not start: the user fixes an argument, a file or a service."""


def _exit_status(exc: PaampcError) -> int:
    """The one mapping of errors to exit statuses: 2 where the command could not start, 1 where
    a run that started failed."""
    from api.client import TuningError

    if isinstance(exc, TuningError):  # the service refused the request (4xx) or failed (5xx)
        return 1 if exc.retryable else 2
    return 2 if isinstance(exc, _CANNOT_START) else 1


COMMANDS = {
    "solve": cmd_solve,
    "synth": cmd_synth,
    "training-view": cmd_training_view,
    "train": cmd_train,
    "robot-sim": cmd_robot_sim,
    "token": cmd_token,
    "serve": cmd_serve,
    "training-service": cmd_training_service,
    "campaign": cmd_campaign,
}


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("paampc: error: interrupted", file=sys.stderr)
        return 130
    except PaampcError as exc:
        print(f"paampc: error: {one_line(exc)}", file=sys.stderr)
        return _exit_status(exc)
    except Exception as exc:  # a bug: still one line, the traceback on request
        if os.environ.get("PAAMPC_DEBUG"):
            raise
        print(
            f"paampc: error: unexpected {type(exc).__name__}: {one_line(exc)} (PAAMPC_DEBUG=1 shows where)",
            file=sys.stderr,
        )
        return 1


__all__ = ["build_parser", "main"]
