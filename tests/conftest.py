"""Shared test setup: hypothesis profiles (``HYPOTHESIS_PROFILE=ci|dev|thorough``)."""

import os

from hypothesis import HealthCheck, settings

settings.register_profile("dev", max_examples=50, deadline=None)
# CI explores the same examples every run (derandomize): a red CI is always reproducible, never a
# lucky draw; `HYPOTHESIS_PROFILE=thorough` searches widely with fresh randomness.
settings.register_profile(
    "ci",
    max_examples=100,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("thorough", max_examples=2000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
