"""Shared test set-up: hypothesis profile and the location of the real data."""

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Timings on the 2-core CI machine are noisy: no per-example deadline. Performance
# targets live in `coarm bench`, never in tests.
settings.register_profile("coarm", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "coarm"))

#: ../shared/data beside the checkout (never copied into the repository).
SHARED_DATA = Path(os.environ.get("COARM_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def shared_data(*parts):
    """Path of a file under ../shared/data, or skip the test saying why."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not present: {path} (set COARM_SHARED_DATA to its folder)")
    return path
