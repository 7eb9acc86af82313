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

TASK_SETS: MappingProxyType[str, TaskSet] = MappingProxyType(
    {
        "mt1": TaskSet("metaworld", ("reach-v3",)),
        "mt3": TaskSet("metaworld", ("reach-v3", "drawer-close-v3", "button-press-topdown-v3")),
        "mt10": TaskSet("metaworld", MT10_TASKS),
        "mt50": TaskSet("metaworld", MT50_TASKS),
    }
)
"""All task sets, keyed by lower-case name (read-only)."""


def canonical_name(name: str) -> str:
    """Return the registry key for `name` (case-insensitive), or raise `UnknownTaskSetError`."""
    key = name.strip().lower() if isinstance(name, str) else None
    if key not in TASK_SETS:
        raise UnknownTaskSetError(
            f"unknown task set {name!r}; valid choices: {', '.join(TASK_SETS)}"
        )
    return key


def get_task_set(name: str) -> TaskSet:
    """Look up a task set by name (case-insensitive); raise `UnknownTaskSetError` if unknown."""
    return TASK_SETS[canonical_name(name)]
