"""Example counts of the property tests: CI's, or scaled for a bug hunt."""

from __future__ import annotations

import os

#: Examples of a property test in CI (the hypothesis profile of ``conftest.py``).
CI_EXAMPLES = 60


def hunt_examples() -> int:
    """Examples per property test: ``PARACOORD_HYPOTHESIS_EXAMPLES``, else CI's."""
    return int(os.environ.get("PARACOORD_HYPOTHESIS_EXAMPLES", str(CI_EXAMPLES)))


def derandomized() -> bool:
    """Fixed examples (CI) unless ``PARACOORD_HYPOTHESIS_DERANDOMIZE=0`` asks for new ones."""
    return os.environ.get("PARACOORD_HYPOTHESIS_DERANDOMIZE", "1") != "0"


def examples(ci_count: int) -> int:
    """A test's own count ``ci_count`` in CI, scaled like the others in a bug hunt.

    Tests that draw fewer (costly examples) or more (cheap ones) than the profile's
    count set their own; ``PARACOORD_HYPOTHESIS_EXAMPLES=N`` multiplies it by
    ``N / 60``, as it does the profile's.
    """
    return max(1, round(ci_count * hunt_examples() / CI_EXAMPLES))
