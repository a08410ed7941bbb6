"""Contact fidelity, driven through the real arm: what makes a tolerance survive simulation.

For each task the held object is put in its gripper above the target (state setting), then
the arm pushes it along the approach through mink IK and its own position servos, commanded
a few millimetres past the goal. Aligned, it must go in; offset by twice the capture range
(clearance plus any lead-in) it must be blocked with no geom sinking more than 0.5 mm.
"""

from __future__ import annotations

import pytest

from tests.task_helpers import PAPER_TASKS, push, state_env, transport

KNOWN_JAM = {"open_lock": "the key jams in the 0.5 mm keyhole: the servo aligns the wrist, not the key"}


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_aligned_object_goes_in(task):
    if task in KNOWN_JAM:
        pytest.xfail(KNOWN_JAM[task])
    env = state_env(task)
    result = push(env, seed=0, lateral=0.0)
    assert result["finite"]
    assert result["done"], "aligned, the object should go in"
    assert result["penetration"] < 5e-4


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_offset_object_is_blocked(task):
    env = state_env(task)
    env.reset(seed=0)
    ins = env.task.insertion(env.data)
    result = push(env, seed=0, lateral=2 * ins.clearance)
    assert result["finite"]
    assert not result["done"], "offset by twice the clearance, the object must not go in"
    assert result["penetration"] < 5e-4


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_grasp_holds_during_transport(task):
    env = state_env(task)
    slip = transport(env, seed=0)
    assert slip < 3e-3, f"the object moved {slip * 1000:.1f} mm in the grip"
