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
]


@pytest.mark.parametrize("err", CASES, ids=lambda e: type(e).__name__)
def test_round_trip_keeps_type_message_and_attributes(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err) and back.__dict__ == err.__dict__
