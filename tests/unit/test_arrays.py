"""core.arrays: the overlapping row views the MFCC, regressor and post-filter stack with."""

import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from headsync.core.arrays import overlapping_rows


@pytest.mark.parametrize(("count", "width", "step"), [(1, 5, 3), (4, 559, 13), (7, 150, 12)])
def test_rows_are_the_sliding_windows_and_read_only(count, width, step):
    flat = np.random.default_rng(0).standard_normal((count - 1) * step + width + 2)
    rows = overlapping_rows(flat, count, width, step)
    np.testing.assert_array_equal(rows, sliding_window_view(flat, width)[::step][:count])
    with pytest.raises(ValueError):
        rows[0, 0] = 1.0


def test_rows_past_the_end_or_a_strided_input_are_refused():
    flat = np.arange(10.0)
    with pytest.raises(ValueError, match="run past 10"):
        overlapping_rows(flat, 3, 5, 3)  # the third row would need values 6..10
    with pytest.raises(ValueError, match="contiguous"):
        overlapping_rows(flat[::2], 1, 2, 1)
