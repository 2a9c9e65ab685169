"""Units of the RCV evaluation: average precision against hand computations."""

import numpy as np
import pytest

from goalgrasp_data.rcv.evaluate import average_precision


def test_average_precision_hand_cases():
    assert average_precision([0.9, 0.8], [1, 1], 2) == pytest.approx(1.0)
    assert average_precision([0.9, 0.8], [1, 0], 2) == pytest.approx(0.5)
    # TP, FP, TP over 2 GT: precision 1 at recall .5, 2/3 at recall 1 -> 0.5 * 1 + 0.5 * 2/3
    assert average_precision([0.9, 0.8, 0.7], [1, 0, 1], 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision([], [], 3) == 0.0
    assert np.isnan(average_precision([0.5], [0], 0))
