"""The control loop outside the controller is made faster without changing a number.

Every case of `speed_loop_cases` is run and compared, trace, summary and final state, with the
traces recorded from the loop before its speed-up (tests/data/speed_loop_reference.npz, written
by tests/data/make_speed_loop_reference.py). Wall-clock columns are left out.
"""

from pathlib import Path

import numpy as np
import pytest
from speed_loop_cases import CASES, run_case

REFERENCE = Path(__file__).parent / "data" / "speed_loop_reference.npz"


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("name", sorted(CASES))
def test_loop_reproduces_the_reference_traces(name: str, reference: dict[str, np.ndarray]) -> None:
    got = run_case(name)
    np.testing.assert_array_equal(got["summary_keys"], reference[f"{name}/summary_keys"])
    for key in ("trace", "summary_values", "state"):
        np.testing.assert_allclose(got[key], reference[f"{name}/{key}"], rtol=0, atol=1e-12)
