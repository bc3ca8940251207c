"""Meta-World get_state/set_state: a restored state continues its episode bit for bit, even after a reset to
another layout in between (the demo re-renders saved moments from other cameras with it). Real simulator."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_same

from marvl_envs import catalog
from marvl_envs.compose import make_adapter

# window-close and drawer-open move bodies and the goal site in the model at reset; pick-place is contact-rich
# (a grasp), where recomputing the constraints after a restore changed the next steps
TASKS = ("window-close", "drawer-open", "pick-place")


def adapter(task: str, quality: str = "fast"):
    reg = catalog.registry()
    return make_adapter(reg.tasks[task], reg.camera(task, None), (48, 48), quality, "flat")


@pytest.mark.parametrize("task", TASKS)
def test_set_state_restores_the_episode_exactly_after_another_layout(task):
    sim = adapter(task)
    try:
        sim.reset(3)
        oracle = sim.make_oracle()
        for _ in range(40):
            sim.step(oracle())
        state, frame = sim.get_state(), sim.render()
        actions = [oracle() for _ in range(3)] + list(np.random.default_rng(0).uniform(-1, 1, (12, 4)))

        def run() -> list:
            steps = []
            for a in actions:
                obs, info = sim.step(np.asarray(a, np.float32))  # info holds the dense reward and success
                steps.append((obs, info, sim.signals()))
            return [*steps, sim.render()]

        first = run()
        sim.reset(4)  # another layout: another goal, and the task's bodies elsewhere in the model
        assert not np.array_equal(sim.render(), frame)
        sim.set_state(state)
        assert np.array_equal(sim.render(), frame)
        assert_same(run(), first)
    finally:
        sim.close()


def test_restored_state_resumes_the_unseeded_layout_sequence():
    sim = adapter("window-close")
    try:
        sim.reset(5)
        state = sim.get_state()
        layouts = []
        for _ in range(2):
            sim.set_state(state)
            sim.reset(None)  # the next layout comes from the env's generator, saved with the state
            layouts.append(sim.render())
        assert np.array_equal(layouts[0], layouts[1])
    finally:
        sim.close()
