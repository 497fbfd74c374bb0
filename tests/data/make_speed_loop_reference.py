"""Write tests/data/speed_loop_reference.npz: the golden traces of tests/test_speed_loop.py.

Run it from the repository root on the code whose behaviour is the reference:

    .venv/bin/python tests/data/make_speed_loop_reference.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS))
sys.path.insert(0, str(TESTS.parent))

from speed_loop_cases import CASES, run_case  # noqa: E402


def main() -> None:
    arrays = {}
    for name in CASES:
        for key, value in run_case(name).items():
            arrays[f"{name}/{key}"] = value
        print(name, arrays[f"{name}/trace"].shape)
    np.savez_compressed(TESTS / "data" / "speed_loop_reference.npz", **arrays)


if __name__ == "__main__":
    main()
