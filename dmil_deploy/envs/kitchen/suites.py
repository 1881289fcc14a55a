"""The Kitchen suites: 4-task orders to train on, and the paper's four unseen tasks, each with its excluded object.

A task is an order of four sub-tasks, named as a comma list ("microwave,kettle,top-burner,light-switch"; the env's
own names have spaces, which are accepted too).

Training orders (`ORDERS`): (s_i, s_i+d, s_i+2d, s_i+3d) over the seven sub-tasks taken cyclically, for every
start i and step d in 1..6: 42 distinct orders, in which each sub-task stands in each of the four positions six
times; less the 6 that put the hinge cabinet before the top burner, which our experts cannot do (`expert_can_do`):
36 orders, each sub-task in each position 3 to 6 times. A split trains on the orders that do not name its
excluded object; a demonstration that moves any object its order does not name is never kept
(`Episode.demonstrates`), so none of them touches the excluded object.

Suites (`SUITES`), the paper's Table 2 (bold: the object no training demonstration touches):

    Kitchen-TopBurner     microwave, kettle, **top burner**, light switch
    Kitchen-Microwave     **microwave**, bottom burner, light switch, slide cabinet
    Kitchen-Kettle        microwave, **kettle**, hinge cabinet, slide cabinet
    Kitchen-SlideCabinet  microwave, kettle, hinge cabinet, **slide cabinet**
    Kitchen               all 36 orders, and the three distinct unseen orders as its test split: one
                          collection for every split (`--split-of` picks a split's tasks), and the shipped
                          bundle's training set

Validation splits (`VALIDATION_SUITES`), built like the paper's but excluding an object no test split excludes,
so that settings are chosen without looking at a test split; each unseen order is one of the 36 (its few-shot
demonstrations are in the one collection), with the excluded object first, second and third:

    Kitchen-Val-BottomBurner  **bottom burner**, top burner, light switch, slide cabinet
    Kitchen-Val-LightSwitch   top burner, **light switch**, slide cabinet, hinge cabinet
    Kitchen-Val-HingeCabinet  microwave, top burner, **hinge cabinet**, bottom burner
    Kitchen-Val-Orders        the shipped bundle's: 3 of the 36 orders held out (unseen orders of known sub-tasks)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

SUBTASKS = (
    "microwave",
    "kettle",
    "bottom burner",
    "top burner",
    "light switch",
    "slide cabinet",
    "hinge cabinet",
)


def task_name(order: tuple[str, ...]) -> str:
    """A task's name (its files' and the command lines'): "microwave,kettle,top-burner,light-switch"."""
    return ",".join(n.replace(" ", "-") for n in order)


def subtask_name(name: str) -> str:
    """The env's spelling of a sub-task name ("top-burner", "Top_Burner" -> "top burner")."""
    canonical = re.sub(r"[\s_-]+", " ", name.strip().lower())
    if canonical not in SUBTASKS:
        raise ValueError(f"unknown kitchen sub-task {name!r}; the sub-tasks are: {', '.join(SUBTASKS)}")
    return canonical


def parse_task(task: str) -> tuple[str, ...]:
    """ "microwave,kettle,top-burner,light switch" -> the env's names, in order; refuses unknown names and repeats."""
    names = tuple(subtask_name(n) for n in task.split(",") if n.strip())
    if not names:
        raise ValueError(f"empty kitchen task {task!r}; give a comma list of: {', '.join(SUBTASKS)}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"kitchen task {task!r} repeats {repeated}; each sub-task may appear once")
    return names


def expert_can_do(order: tuple[str, ...]) -> bool:
    """False for the orders our scripted experts cannot complete: the hinge cabinet before the top burner. The
    opened right door hangs over the top-burner knob's approach (its lower edge is 6 cm above the knob) and the
    hand catches on it (measured: 0 of 4 seeds in each such order, experiments/kitchen-experts/check.py)."""
    return not (
        "hinge cabinet" in order and "top burner" in order and order.index("hinge cabinet") < order.index("top burner")
    )


def training_orders() -> list[tuple[str, ...]]:
    n = len(SUBTASKS)
    cyclic = [tuple(SUBTASKS[(i + j * d) % n] for j in range(4)) for d in range(1, n) for i in range(n)]
    return [order for order in cyclic if expert_can_do(order)]


ORDERS = training_orders()


@dataclass(frozen=True)
class UnseenTask:
    order: tuple[str, ...]
    excluded: str  # no training demonstration names or moves it


SUITES = {
    "Kitchen-TopBurner": UnseenTask(("microwave", "kettle", "top burner", "light switch"), "top burner"),
    "Kitchen-Microwave": UnseenTask(("microwave", "bottom burner", "light switch", "slide cabinet"), "microwave"),
    "Kitchen-Kettle": UnseenTask(("microwave", "kettle", "hinge cabinet", "slide cabinet"), "kettle"),
    "Kitchen-SlideCabinet": UnseenTask(("microwave", "kettle", "hinge cabinet", "slide cabinet"), "slide cabinet"),
}


VALIDATION_SUITES = {
    "Kitchen-Val-BottomBurner": UnseenTask(
        ("bottom burner", "top burner", "light switch", "slide cabinet"), "bottom burner"
    ),
    "Kitchen-Val-LightSwitch": UnseenTask(
        ("top burner", "light switch", "slide cabinet", "hinge cabinet"), "light switch"
    ),
    "Kitchen-Val-HingeCabinet": UnseenTask(
        ("microwave", "top burner", "hinge cabinet", "bottom burner"), "hinge cabinet"
    ),
}
VALIDATION_ORDERS = [task_name(ORDERS[i]) for i in (0, 12, 24)]  # fixed before the first validation run
ORDERS_VALIDATION_SUITE = "Kitchen-Val-Orders"  # trains on the other 33 orders, tests on VALIDATION_ORDERS


UNSEEN_ORDERS = list(dict.fromkeys(task_name(u.order) for u in SUITES.values()))  # Kettle and SlideCabinet share one


def suite_tasks(suite: str) -> dict[str, list[str]]:
    """{"train": [...], "test": [...]} of a Kitchen suite, or of a ';'-separated list of orders (all training)."""
    if suite == "Kitchen":
        return {"train": [task_name(o) for o in ORDERS], "test": UNSEEN_ORDERS}
    if suite == ORDERS_VALIDATION_SUITE:
        return {"train": [task_name(o) for o in ORDERS if task_name(o) not in VALIDATION_ORDERS],
                "test": VALIDATION_ORDERS}  # fmt: skip
    if suite in SUITES or suite in VALIDATION_SUITES:
        unseen = SUITES.get(suite) or VALIDATION_SUITES[suite]
        train = [task_name(o) for o in ORDERS if unseen.excluded not in o]
        return {"train": train, "test": [task_name(unseen.order)]}
    if "," not in suite:
        raise ValueError(
            f"unknown kitchen suite {suite!r}; suites: Kitchen, "
            f"{', '.join([*SUITES, *VALIDATION_SUITES, ORDERS_VALIDATION_SUITE])}, or orders"
        )
    return {"train": [task_name(parse_task(t)) for t in suite.split(";") if t.strip()], "test": []}
