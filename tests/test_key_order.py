"""Each task's key conditions turn true in the order its scripted plan intends.

Key moments (a key condition flipping) drive paper Eq. 2's weights and the partial-credit
report, so a condition that reads the wrong gripper or flips at the wrong time silently
corrupts both. Here every task's scripted demo is recorded with a trace of its plan segments,
and held to the task's declared `key_order` and `grasp_keys`.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stair_bench.demos.demonstrator import demo_env, record
from stair_bench.demos.styles import get_style
from stair_bench.tasks import get_task, paper_tasks

SEED = 7301  # not a generator default, not an evaluation seed


def violations(task: str, style: str, seed: int = SEED) -> list[str]:
    """What in one scripted demo breaks the task's declared key order (empty: none)."""
    cls = get_task(task)
    trace: list[tuple[int, str, tuple[str, ...]]] = []
    demo = record(task, get_style(style), seed, images=False, trace=trace)
    env = demo_env(task, False, 128)  # still at the demo's final state
    keys = np.vstack([demo.frames["key_conditions"], list(env.task.key_conditions(env.data).values())]).astype(bool)
    names = list(demo.key_names)
    out = [] if demo.success else [f"the {style} demo of seed {seed} failed"]
    unknown = [k for k in (*cls.key_order, *cls.grasp_keys) if k not in names]
    if unknown:
        return [*out, f"declared conditions {unknown} are not among {names}"]
    first = {}
    for name in cls.key_order:
        on = np.flatnonzero(keys[:, names.index(name)])
        if len(on) == 0:
            out.append(f"{name} never turns true")
        else:
            first[name] = int(on[0])
    seen = [n for n in cls.key_order if n in first]
    for a, b in itertools.pairwise(seen):
        if first[b] < first[a]:
            out.append(f"{b} turns true at frame {first[b]}, before {a} (frame {first[a]})")
    starts = [s for s, _, _ in trace]

    def grasp_of(i: int, side: str) -> bool:
        return i >= 0 and trace[i][1] == "grasp" and side in trace[i][2]

    for name, side in cls.grasp_keys.items():
        if name not in first:
            continue
        i = int(np.searchsorted(starts, first[name], side="right")) - 1
        # during that arm's grasp, or the segment right after it (a thin part's second finger
        # can meet it as the lift begins)
        if not (grasp_of(i, side) or grasp_of(i - 1, side)):
            _, seg, sides = trace[max(i, 0)]
            out.append(f"{name} first turns true in segment {seg!r} of {sides}, not in the {side} arm's grasp")
    return out


@pytest.mark.parametrize("task", [t.name for t in paper_tasks()])
def test_fluent_demo_meets_the_key_order(task):
    assert violations(task, "fluent") == []


@pytest.mark.parametrize("task", [t.name for t in paper_tasks()])
def test_deliberate_demo_meets_the_key_order(task):
    assert violations(task, "deliberate") == []


def test_a_condition_reading_the_wrong_gripper_is_caught(monkeypatch):
    """open_lock's key grasp read from the left fingers instead of the right."""
    cls = get_task("open_lock")
    real = cls.key_conditions

    def slipped(self, data):
        cond = real(self, data)
        cond["key_grasped"] = self._left <= self._key_contacts.touching(data)
        return cond

    monkeypatch.setattr(cls, "key_conditions", slipped)
    found = violations("open_lock", "fluent")
    assert any("key_grasped" in v for v in found), found
