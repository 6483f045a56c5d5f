"""Test helpers: the launch-free harness (:mod:`sandwich_estimator.testing.harness`)."""
