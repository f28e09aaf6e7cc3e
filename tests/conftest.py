"""Shared test settings: hypothesis profiles (CI is a shared 2-core machine)."""

from __future__ import annotations

from hypothesis import HealthCheck, Phase, settings

from tests.hypothesis_budget import derandomized, hunt_examples

settings.register_profile(
    "ci",
    max_examples=hunt_examples(),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    # Fixed examples for CI; PARACOORD_HYPOTHESIS_DERANDOMIZE=0 draws new ones each run
    # (with --hypothesis-seed to repeat one) for longer bug hunts.
    derandomize=derandomized(),
    print_blob=True,
    # Shrinking random QPs can take minutes; the failing example is printed unshrunk.
    phases=(Phase.explicit, Phase.reuse, Phase.generate),
)
settings.load_profile("ci")
