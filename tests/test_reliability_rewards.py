"""Rewards must come from the signal, threshold and precision they were measured with (the reliability issue,
round 3, items 1-4). Real simulators and real (offline) encoders."""

from __future__ import annotations

import numpy as np
import pytest

from marvl_envs import catalog
from marvl_envs.compose import make_adapter


def metaworld_adapter(task: str):
    reg = catalog.registry()
    return make_adapter(reg.tasks[task], reg.camera(task, None), (32, 32), "fast", "flat")


@pytest.mark.parametrize("task", ["door-open", "door-close"])
def test_asking_the_scripted_expert_for_an_action_changes_no_signal(task):
    """door-open's expert does ``pos_door[0] -= 0.05`` on the observation it is given, door-close's edits
    obs[4:7] too: given the adapter's own array, they moved tcp_to_obj (and the obj_moved baseline)."""
    sim = metaworld_adapter(task)
    try:
        sim.reset(3, fresh=True)
        before = sim.signals()
        sim.make_oracle()()
        assert sim.signals() == before
    finally:
        sim.close()


def test_door_open_obj_moved_reads_zero_while_the_door_is_still():
    """The reset observation is obj_moved's baseline; the expert's edit of it read +0.05 from the first step."""
    sim = metaworld_adapter("door-open")
    try:
        sim.reset(3, fresh=True)
        sim.make_oracle()()
        sim.step(np.zeros(4, np.float32))  # the arm at rest: the door does not move
        assert sim.signals()["obj_moved"] < 1e-3
    finally:
        sim.close()
