"""Every paampc error survives pickling with its context (Ray ships worker errors pickled)."""

from __future__ import annotations

import pickle

import pytest

from workers import errors

CASES = [
    errors.InvalidInputError("x0", "needs 4 values"),
    errors.UnknownSystemError("segway", ["cartpole"]),
    errors.DatasetError("/data/ds", "has only 3 ok samples"),
    errors.NotFoundError("job", "abc"),
    errors.ConflictError("job", "abc", "succeeded", "already finished"),
    errors.ServiceUnavailableError("database", "postgresql+psycopg://postgres@127.0.0.1:1/x", "Connection refused"),
]


@pytest.mark.parametrize("err", CASES, ids=lambda e: type(e).__name__)
def test_round_trip_keeps_type_message_and_attributes(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err) and back.__dict__ == err.__dict__


def _paampc_exception_classes() -> list[type[BaseException]]:
    """Every exception class defined in api/, services/ and workers/."""
    import importlib
    import inspect
    import pkgutil
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    found = []
    for package in ("api", "services", "workers"):
        for info in pkgutil.walk_packages([str(root / package)], prefix=f"{package}."):
            if ".migrations" in info.name:
                continue  # alembic scripts, run by alembic, not importable on their own
            module = importlib.import_module(info.name)
            found += [
                cls
                for _, cls in inspect.getmembers(module, inspect.isclass)
                if issubclass(cls, BaseException) and cls.__module__ == module.__name__
            ]
    return found


def test_every_exception_class_derives_from_the_one_root():
    classes = _paampc_exception_classes()
    assert any(cls.__name__ == "TuningError" for cls in classes)  # the walk reaches api/
    assert [cls.__qualname__ for cls in classes if not issubclass(cls, errors.PaampcError)] == []


def test_a_client_error_pickles_like_the_others():
    from api.client import TuningError

    back = pickle.loads(pickle.dumps(TuningError(503, "busy")))
    assert (back.status, back.body, back.retryable, str(back)) == (503, "busy", True, "HTTP 503: busy")
