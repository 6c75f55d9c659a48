"""common.science.tasks: the task suite's operators and environments are the ones the module documents,
names parse, and in the simulator each task exercises what it is for (motion, contact)."""

import numpy as np
import pytest

from common.science.channel import ChannelSpec, DelayModel
from common.science.sim import Scenario, simulate
from common.science.tasks import TASK_NAMES, task, tasks


def const(ms: float) -> ChannelSpec:
    return ChannelSpec(DelayModel("const", mean=ms / 1e3))


def test_each_task_is_the_documented_operator_and_environment():
    wall = task("wall")
    assert wall.operator.kind == "step" and wall.operator.amplitude == 2.0 and wall.operator.start == 0.1
    assert (wall.wall.stiffness, wall.wall.position) == (500.0, 0.05)
    free = task("free")
    assert free.operator.kind == "track" and free.wall.stiffness == 0.0  # no wall within reach
    r, _ = free.operator.reference(np.array([0.0, 0.2, 1.0, 2.6, 3.4, 5.0]))
    assert np.allclose(r, [0, 0, 0.05, 0.05, 0, 0])  # 0 -> 5 cm in 0.8 s, a 1.6 s rest, back to 0
    cyc = task("cycle")
    r, _ = cyc.operator.reference(np.linspace(0, 60, 60001))
    assert r.max() == pytest.approx(0.04) and r.min() == pytest.approx(-0.01)  # through the wall at 2 cm and back
    assert (cyc.wall.stiffness, cyc.wall.position) == (500.0, 0.02)
    # the intended path covers every run the table and the experiment make (two minutes)
    assert free.operator.points[-1][0] >= 120.0 and np.all(np.diff([p[0] for p in free.operator.points]) >= 0)


def test_task_lists():
    assert [t.name for t in tasks("free, cycle")] == ["free", "cycle"]
    assert tasks("all") == [task(n) for n in TASK_NAMES]
    with pytest.raises(ValueError, match="not 'juggle'"):
        tasks("wall,juggle")


def test_tasks_exercise_motion_and_contact():
    assert [t.name for t in tasks("all")] == list(TASK_NAMES)
    with pytest.raises(ValueError, match="task must be one of"):
        task("dance")
    out = {}
    for tk in tasks("all"):
        _, b = simulate(Scenario(operator=tk.operator, wall=tk.wall, m2s=const(20), duration=6.0))
        s = b.series
        out[tk.name] = (float(np.abs(s["F_env"]).max()), float(np.ptp(s["x_s"])), float(np.abs(s["xdot_s"]).max()))
    assert out["free"][0] == 0.0 and out["free"][1] > 0.04  # free space: no contact, 5 cm reaches
    assert out["cycle"][0] > 1.0 and out["cycle"][1] > 0.03  # motion and contact
    assert out["wall"][0] > 1.0  # the seed's push into the wall

