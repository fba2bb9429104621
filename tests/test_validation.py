"""Shared argument checks in flowctl._validation."""

import numpy as np
import pytest

from flowctl._validation import as_finite_array


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_counted(bad):
    x = np.ones((40, 30))
    x[3, 4] = bad
    x[7, 1] = bad
    with pytest.raises(ValueError, match="x contains 2 non-finite"):
        as_finite_array(x, "x")


def test_inf_and_minus_inf_that_cancel_in_a_sum_are_caught():
    x = np.array([np.inf, -np.inf, 1.0])  # the sum is NaN, not a finite number
    with pytest.raises(ValueError, match="2 non-finite"):
        as_finite_array(x, "x")


def test_finite_values_whose_sum_overflows_are_accepted():
    # the fast check (a finite sum) fails here, the exact element-wise check must pass
    x = np.full(4, 1e308)
    with np.errstate(over="ignore"):
        assert not np.isfinite(x.sum())
    np.testing.assert_array_equal(as_finite_array(x, "x"), x)


def test_ndim_and_type_errors():
    with pytest.raises(ValueError, match="ndim"):
        as_finite_array(np.ones(3), "y", ndim=2)
    with pytest.raises(TypeError, match="numeric array"):
        as_finite_array("abc", "y")
