"""The task suite the gain table is built for and the experiment scores (issue 15).

- ``wall``: the seed's task (Sec. IV): a 2 N step push from 0.1 s into a 500 N/m wall 5 cm away.
- ``free``: free-space motion then rest: the hand (an impedance 200 N/m, 10 N s/m tracking an
  intended position, common.science.plant "track") reaches 0 -> 5 cm -> 0 in 0.8 s minimum-jerk moves with
  1.6 s rests, no wall within reach; measures tracking, effort and drift at rest.
- ``cycle``: push/pull cycles against the wall: the hand moves 0 -> 4 cm (the wall is at 2 cm, 500 N/m)
  and back to -1 cm every 2.4 s (motion + contact).

A task fixes the operator and the environment; the channel and the controller come from the scenario.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.science.plant import OperatorProfile, Wall

TASK_NAMES = ("wall", "free", "cycle")


@dataclass(frozen=True)
class Task:
    """One task of the suite: what the operator does and what the slave touches.

    Parameters
    ----------
    name : str
        One of :data:`TASK_NAMES`.
    operator : OperatorProfile
        The simulated operator.
    wall : Wall
        The environment.
    """
    name: str
    operator: OperatorProfile
    wall: Wall


def _moves(levels, move_s: float = 0.8, rest_s: float = 1.6, duration: float = 120.0):
    """Points (t, x) visiting ``levels`` cyclically: a minimum-jerk move of ``move_s`` then a rest."""
    pts = [(0.0, 0.0), (0.2, 0.0)]
    t, k = 0.2, 0
    while t < duration:
        x = levels[k % len(levels)]
        pts += [(t + move_s, x), (t + move_s + rest_s, x)]
        t += move_s + rest_s
        k += 1
    return tuple(pts)


def task(name: str) -> Task:
    """The task of a name (module docstring).

    Parameters
    ----------
    name : str
        ``wall``, ``free`` or ``cycle``.

    Returns
    -------
    Task

    Raises
    ------
    ValueError
        Another name.
    """
    if name == "wall":
        return Task("wall", OperatorProfile("step", amplitude=2.0, start=0.1), Wall())
    if name == "free":
        return Task("free", OperatorProfile("track", points=_moves((0.05, 0.0))),
                    Wall(stiffness=0.0, damping=0.0, position=1.0))
    if name == "cycle":
        return Task("cycle", OperatorProfile("track", points=_moves((0.04, -0.01), move_s=0.6, rest_s=0.6)),
                    Wall(stiffness=500.0, position=0.02))
    raise ValueError(f"task must be one of {', '.join(TASK_NAMES)} (or all), not {name!r}")


def tasks(spec: str) -> list[Task]:
    """The tasks of a list.

    Parameters
    ----------
    spec : str
        ``all`` or a comma-separated list of task names.

    Returns
    -------
    list of Task
    """
    names = TASK_NAMES if spec == "all" else [s.strip() for s in spec.split(",") if s.strip()]
    return [task(n) for n in names]
