"""Shared fixtures: the shipped robot is expanded once per test session."""

import pytest

from duckiesim.robot import load_robot


@pytest.fixture(scope="session")
def mybot():
    return load_robot()
