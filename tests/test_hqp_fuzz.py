"""Property-based fuzzing of the HQP against the independent quadprog cascade (``-m fuzz``).

The same check as tests/test_hqp.py (slack norms level by level never above the oracle's and
equal to them until the oracle misses an optimum the solver's x proves better, the least-norm
x, reported slack and active rows equal to the real ones) on ``FUZZ_EXAMPLES`` random
problems (at least 10^4; ``TASKPRIO_FUZZ_EXAMPLES`` overrides), drawn by hypothesis over the
generator families and seeds, each solved cold (the fast path or its fallback, the cascade)
and again warm, by the active-set fast path (its backend asserted). The default run executes
the fixed seeded subset of tests/test_hqp.py (over 10^3 problems).
"""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_hqp import FAMILIES, check_against_oracle, make_problem, solve_cold_and_warm

#: Random problems of the fuzz run.
FUZZ_EXAMPLES = int(os.environ.get("TASKPRIO_FUZZ_EXAMPLES", "10000"))


@pytest.mark.fuzz
@settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    derandomize=False,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(FAMILIES))
def test_fuzz_matches_independent_cascade(seed: int, family: str) -> None:
    problem = make_problem(seed, family)
    check_against_oracle(problem, *solve_cold_and_warm(problem))


def test_fuzz_count_is_at_least_ten_thousand() -> None:
    assert FUZZ_EXAMPLES >= 10_000 or "TASKPRIO_FUZZ_EXAMPLES" in os.environ
