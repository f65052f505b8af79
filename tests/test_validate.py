import numpy as np
import pytest

from jaxdrn._validate import (
    check_choice,
    check_finite,
    check_positive,
    check_positive_int,
    check_shape,
)


def test_check_finite_locates_first_bad_entry():
    u = np.zeros((20, 2))
    u[17, 1] = np.nan
    with pytest.raises(ValueError, match=r"u\[17, 1\] is NaN"):
        check_finite("u", u)
    u[17, 1] = -np.inf
    with pytest.raises(ValueError, match=r"u\[17, 1\] is -inf"):
        check_finite("u", u)


def test_check_positive_names_argument():
    with pytest.raises(ValueError, match="`m1` must be positive"):
        check_positive("m1", -1.0)
    check_positive("B", 0.0, allow_zero=True)


def test_check_int_choice_shape():
    with pytest.raises(ValueError, match="epochs"):
        check_positive_int("epochs", 0)
    with pytest.raises(TypeError, match="epochs"):
        check_positive_int("epochs", 1.5)
    with pytest.raises(ValueError, match="method"):
        check_choice("method", "sgd", ("lm", "adam", "gd"))
    with pytest.raises(ValueError, match=r"`u` must have shape \(\*, 2\)"):
        check_shape("u", np.zeros((3, 3)), (None, 2))
