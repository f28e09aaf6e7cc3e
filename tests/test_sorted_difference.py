"""The rewind's set difference of sorted active-row keys, against numpy's ``setdiff1d``."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from agents.qp.path_solver import _sorted_difference

_keys = st.lists(st.integers(0, 200), max_size=40, unique=True).map(
    lambda values: np.array(sorted(values), dtype=np.int64))


@given(a=_keys, b=_keys)
def test_the_sorted_difference_is_numpys(a, b):
    expected = np.setdiff1d(a, b, assume_unique=True)
    np.testing.assert_array_equal(_sorted_difference(a, b), expected)
    np.testing.assert_array_equal(_sorted_difference(b, a), np.setdiff1d(b, a,
                                                                          assume_unique=True))


def test_keys_past_the_end_of_the_other_set_are_kept():
    # The search puts them after the last entry: compared against the last, not read past it.
    np.testing.assert_array_equal(_sorted_difference(np.array([1, 5, 9]), np.array([1, 5])),
                                  [9])
    np.testing.assert_array_equal(_sorted_difference(np.array([3]), np.array([], dtype=int)),
                                  [3])
