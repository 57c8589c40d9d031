"""Fixtures shared by the task tests."""
import pytest

from lalo.task.manipulation import ArmPlanner


@pytest.fixture(scope="module")
def planner():
    """The default arm planner (pinocchio IK of the shipped robot); one per test module."""
    return ArmPlanner()
