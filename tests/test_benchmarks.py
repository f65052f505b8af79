"""Smoke test: the quickest invocation of a benchmark's core so the scripts do not rot.

No timing is asserted. Skipped when the `bench` extra (pyrenn) is not installed.
"""

import sys
from pathlib import Path

import pytest

pytest.importorskip("pyrenn")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import peers  # noqa: E402


def test_pyrenn_network_is_the_drn():
    out = peers.check_pyrenn_is_drn(m=3, Q=20)
    assert out["n_weights_pyrenn"] == out["n_weights_drn"] == 6 * 3 + 1
    assert out["equal"], out
