"""The range check every settings class uses: key, value and accepted range in one line."""

import math

import pytest

from avatarkit.checks import check_range
from avatarkit.errors import AvatarkitError


@pytest.mark.parametrize("value,kwargs,message", [
    (0, dict(low=1, integer=True), "k must be an integer >= 1, got 0"),
    (4, dict(low=0, high=3, integer=True), "k must be an integer in 0..3, got 4"),
    (2.0, dict(low=0, high=3, integer=True), "k must be an integer in 0..3, got 2.0"),
    (True, dict(low=0, high=3, integer=True), "k must be an integer in 0..3, got True"),
    (0.0, dict(low=0, high=16, open_low=True), r"k must be a number in \(0, 16\], got 0.0"),
    (1.0, dict(low=0, high=1, open_low=True, open_high=True), r"k must be a number in \(0, 1\), got 1.0"),
    (-1e-9, dict(low=0), "k must be a number >= 0, got -1e-09"),
    (math.nan, dict(), "k must be a finite number, got nan"),
    ("3", dict(low=0), "k must be a number >= 0, got '3'"),
    (None, dict(low=1, integer=True), "k must be an integer >= 1, got None"),
    (9, dict(low=1, high=8, integer=True, why="a limit"), r"k must be an integer in 1..8 \(a limit\), got 9"),
])  # fmt: skip
def test_out_of_range_values_fail_naming_key_value_and_range(value, kwargs, message):
    with pytest.raises(AvatarkitError, match=f"^{message}$"):
        check_range("k", value, **kwargs)


@pytest.mark.parametrize("value,kwargs", [(1, dict(low=1, integer=True)), (16, dict(low=0, high=16, open_low=True)),
                                          (None, dict(low=1, optional=True)), (0.5, dict(low=0, high=1)),
                                          (-3.0, dict())])  # fmt: skip
def test_values_in_range_pass(value, kwargs):
    check_range("k", value, **kwargs)


def test_optional_is_said_in_the_message():
    with pytest.raises(AvatarkitError, match="^data.n_frames must be an integer >= 1 or null, got 0$"):
        check_range("data.n_frames", 0, 1, integer=True, optional=True)
