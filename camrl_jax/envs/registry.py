"""Task-set registry: a case-insensitive name -> (suite, task names) table.

Pure data (imports no simulator), so configs can validate a task-set name cheaply. The task order
of ``mt10``/``mt50`` is Meta-World's ``benchmark.train_classes`` order, i.e. the order of the
environments inside the vector env, and therefore the order of the task axis everywhere.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import NamedTuple


class UnknownTaskSetError(ValueError):
    """Raised for a task-set name that is not in `TASK_SETS`."""


class TaskSet(NamedTuple):
    """A registered task set: the suite that builds it and its task names, in env order."""

    suite: str
    tasks: tuple[str, ...]


MT10_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

MT50_TASKS: tuple[str, ...] = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "hammer-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "pick-place-wall-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "plate-slide-v3",
    "plate-slide-side-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "soccer-v3",
    "stick-push-v3",
    "stick-pull-v3",
    "push-v3",
    "push-wall-v3",
    "push-back-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-open-v3",
    "window-close-v3",
)

# The paper's nine MiniGrid tasks: the hardest variant of each family (training goes through
# easier variants under the mastering-rate teacher, see camrl_jax.envs.minigrid).
MINIGRID9_TASKS: tuple[str, ...] = (
    "MiniGrid-DistShift2-v0",
    "MiniGrid-DoorKey-16x16-v0",
    "MiniGrid-Dynamic-Obstacles-16x16-v0",
    "MiniGrid-Empty-16x16-v0",
    "MiniGrid-Fetch-8x8-N3-v0",
    "MiniGrid-KeyCorridorS6R3-v0",
    "MiniGrid-LavaCrossingS9N3-v0",
    "MiniGrid-LavaGapS7-v0",
    "MiniGrid-MemoryS17Random-v0",
)

# Same-morphology Brax families (camrl_jax.envs.brax): 10 target velocities evenly spaced in
# [0.5, 3.0] m/s, and 8 goal directions evenly spaced on the circle.
CHEETAH_VEL_TASKS: tuple[str, ...] = tuple(
    f"cheetah-vel-{0.5 + i * 2.5 / 9:.3f}" for i in range(10)
)
ANT_DIR_TASKS: tuple[str, ...] = tuple(f"ant-dir-{i * 45}deg" for i in range(8))

# The paper's ten Atari games (gymnasium + ale-py, an optional extra).
ATARI10_TASKS: tuple[str, ...] = tuple(
    f"ALE/{game}-v5"
    for game in (
        "YarsRevenge",
        "Jamesbond",
        "FishingDerby",
        "Venture",
        "DoubleDunk",
        "Kangaroo",
        "IceHockey",
        "ChopperCommand",
        "Krull",
        "Robotank",
    )
)

# The paper's ten Ravens tasks, in its order, re-created on PyBullet (camrl_jax.envs.ravens).
RAVENS10_TASKS: tuple[str, ...] = (
    "block-insertion",
    "place-red-in-green",
    "towers-of-hanoi",
    "align-box-corner",
    "stack-block-pyramid",
    "palletizing-boxes",
    "assembling-kits",
    "packing-boxes",
    "manipulating-rope",
    "sweeping-piles",
)

TASK_SETS: MappingProxyType[str, TaskSet] = MappingProxyType(
    {
        "mt1": TaskSet("metaworld", ("reach-v3",)),
        "mt3": TaskSet("metaworld", ("reach-v3", "drawer-close-v3", "button-press-topdown-v3")),
        "mt10": TaskSet("metaworld", MT10_TASKS),
        "mt50": TaskSet("metaworld", MT50_TASKS),
        "minigrid9": TaskSet("minigrid", MINIGRID9_TASKS),
        "cheetah-vel": TaskSet("brax", CHEETAH_VEL_TASKS),
        "ant-dir": TaskSet("brax", ANT_DIR_TASKS),
        "atari10": TaskSet("atari", ATARI10_TASKS),
        "ravens10": TaskSet("ravens", RAVENS10_TASKS),
    }
)
"""All task sets, keyed by lower-case name (read-only)."""


# Suites whose single tasks can be listed in TASKS (`get_task_set`): the tasks a list may name.
LISTABLE: MappingProxyType[str, tuple[str, ...]] = MappingProxyType(
    {"metaworld": MT50_TASKS, "minigrid": MINIGRID9_TASKS, "ravens": RAVENS10_TASKS}
)


def canonical_name(name: str) -> str:
    """The registry key for `name`: a registered task set (case-insensitive), or a task list
    (`get_task_set`) as its canonical comma-separated names. Raises `UnknownTaskSetError`."""
    key = name.strip().lower() if isinstance(name, str) else None
    if key in TASK_SETS:
        return key
    return ",".join(_listed_tasks(name)[1])


def get_task_set(name: str) -> TaskSet:
    """A registered task set by name (case-insensitive, e.g. 'mt10'), or a comma-separated list
    of task names of one suite, in the given order: Meta-World v3 names (any of MT50's, e.g.
    'reach-v3,push-v3', or one name) or MiniGrid ids of minigrid9. Raises
    `UnknownTaskSetError` naming the closest valid names."""
    key = name.strip().lower() if isinstance(name, str) else None
    if key in TASK_SETS:
        return TASK_SETS[key]
    return TaskSet(*_listed_tasks(name))


SUCCESS_SUITES = ("metaworld", "minigrid", "ravens")
"""Suites whose success rate means something (the others report 0)."""
RETURN_SCORED_SUITES = ("ravens",)
"""Suites whose aggregates score the return although they have a success rate: Ravens' return
is the episode's total reward in [0, 1], what Ravens and the paper report as "success (%)"."""


UNIT_RETURN_SUITES = ("minigrid", "ravens")
"""Suites whose episode return lies in [0, 1] (MiniGrid's `1 - 0.9 t / T` on success, Ravens'
total reward): tables show it with 3 decimals (`return_digits`), the others with 1."""


def return_digits(suite: str | None) -> int:
    """Decimals of a return in a table of `suite`'s tasks (`UNIT_RETURN_SUITES`)."""
    return 3 if suite in UNIT_RETURN_SUITES else 1


def score_metric(suite: str | None) -> str:
    """The score of a table's aggregates: the success rate where the suite has one (except
    `RETURN_SCORED_SUITES`), else the return."""
    scored_by_success = suite in SUCCESS_SUITES and suite not in RETURN_SCORED_SUITES
    return "success" if scored_by_success else "return"


def suite_of_tasks(name) -> str | None:
    """The suite of task set (or task list) `name`, None if it is not one."""
    try:
        return get_task_set(name).suite
    except UnknownTaskSetError:
        return None


def _listed_tasks(name) -> tuple[str, tuple[str, ...]]:
    """`(suite, task names)` of a task list, checked; UnknownTaskSetError otherwise."""
    import difflib

    valid = (
        f"valid choices: {', '.join(TASK_SETS)}, or a comma-separated list of task names (MT50's "
        "Meta-World v3 tasks, minigrid9's MiniGrid ids or ravens10's tasks)"
    )
    if not isinstance(name, str) or not name.strip():
        raise UnknownTaskSetError(f"unknown task set {name!r}; {valid}")
    by_lower = {t.lower(): (suite, t) for suite, tasks in LISTABLE.items() for t in tasks}
    items = [x.strip() for x in name.split(",")]
    found, suites = [], set()
    for item in items:
        if item.lower() not in by_lower:
            close = difflib.get_close_matches(item.lower(), list(TASK_SETS), n=2)
            close += difflib.get_close_matches(item, [t for _, t in by_lower.values()], n=3)
            hint = f" (closest: {', '.join(close)})" if close else ""
            what = f"task {item!r} in {name!r}" if len(items) > 1 else f"task set {item!r}"
            raise UnknownTaskSetError(f"unknown {what}{hint}; {valid}")
        suite, task = by_lower[item.lower()]
        suites.add(suite)
        found.append(task)
    if len(suites) > 1:
        raise UnknownTaskSetError(f"tasks {name!r} mix the suites {', '.join(sorted(suites))}")
    if len(set(found)) < len(found):
        raise UnknownTaskSetError(f"tasks {name!r} name a task twice")
    return suites.pop(), tuple(found)
