"""Shared test configuration: reproducible hypothesis profiles, seeded RNG, offline robots.

Hypothesis profiles (select with ``HYPOTHESIS_PROFILE=<name>``):

- ``ci`` (default): derandomized, so every run draws the same examples; no deadline (a
  shared CI machine is noisy); 50 examples unless a test asks for more.
- ``dev``: random examples (new ones each run), for local bug hunting.
- ``fuzz``: random and 10 000 examples, used with ``pytest -m fuzz``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from taskprio import models
from taskprio.robot import Robot

# tests/ on sys.path whatever the import mode, so test modules can `import helpers`.
_TESTS_DIR = str(Path(__file__).resolve().parent)
if _TESTS_DIR not in sys.path:
    sys.path.insert(0, _TESTS_DIR)

_NO_DEADLINE = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", _NO_DEADLINE, derandomize=True, max_examples=50, print_blob=True)
settings.register_profile("dev", _NO_DEADLINE, max_examples=50)
settings.register_profile("fuzz", _NO_DEADLINE, max_examples=10_000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh generator with a fixed seed for each test."""
    return np.random.default_rng(0)


@pytest.fixture(scope="module")
def arm() -> Robot:
    """The built-in 7-DoF anthropomorphic arm (one per test module)."""
    return models.anthropomorphic7()


@pytest.fixture(scope="module")
def panda() -> Robot:
    """The Franka Panda from example-robot-data (one per test module)."""
    return Robot.from_example_robot_data("panda")
