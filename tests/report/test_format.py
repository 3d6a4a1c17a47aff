"""The one formatter of an estimate and its interval."""

import math

import pytest

from coadapt.report.format import format_duration, format_interval, format_number


def test_brackets_and_plus_minus() -> None:
    assert format_interval(1.0, 0.5, 1.5) == "1.00 [0.50, 1.50]"
    assert format_interval(1.0, 0.25, 1.75, 1) == "1.0 [0.2, 1.8]"
    assert format_interval(5.289, 4.82, 5.758, style="pm") == "5.29 ± 0.47"
    assert format_interval(math.nan, 0.0, 1.0) == "–"
    assert format_interval(2.0, math.nan, 3.0) == "2.00"
    with pytest.raises(ValueError, match="style"):
        format_interval(1.0, 0.0, 2.0, style="nope")


def test_numbers_and_durations() -> None:
    assert format_number(3.14159) == "3.14" and format_number(math.inf) == "n/a"
    assert format_duration(3723.4) == "1 h 02 min 03 s"
    assert format_duration(75) == "1 min 15 s" and format_duration(-1) == "n/a"
