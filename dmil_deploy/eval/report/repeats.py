"""A method repeated over training seeds or few-shot demonstration draws: which results are repeats of one method,
and the row of their mean."""

from __future__ import annotations

import numpy as np

from dmil_deploy.eval.report.cells import cell, cell_stats
from dmil_deploy.eval.report.labels import method_name, schedule_of


def repeat_of(result: dict, what: str) -> int:
    if what == "seed":
        return int(result["train_config"].get("seed", 0))
    return int(result.get("eval_config", {}).get("draw", 0))


def without_repeat(result: dict, what: str) -> dict:
    if what == "seed":
        return {**result, "train_config": {**result["train_config"], "seed": 0}}
    return {**result, "eval_config": {**result.get("eval_config", {}), "draw": 0}}


def repeat_rows(results: list[dict], key: str, schedule: bool, what: str) -> dict[str, dict[str, tuple]]:
    """For a method repeated over training seeds (what='seed') or few-shot demo draws (what='draw'): the mean of
    each cell over the repeats ± its standard error (the repeats' evaluations are independent, so the mean's is
    sqrt(sum se_i^2) / n over their episodes), with each repeat's value (in the order of the repeats)."""
    out: dict[str, dict[str, tuple]] = {}
    for (base, _), members in repeat_groups(results, what, schedule).items():
        runs = sorted((results[i] for i in members), key=lambda r: repeat_of(r, what))  # in the label's order
        seeds = sorted({repeat_of(r, what) for r in runs})
        if len(seeds) < 2:
            continue
        for split in ("train", "test"):
            for suite in sorted({r["suite"] for r in runs}):
                cells, averaged = [], False
                for k in (1, 3):
                    measured = [(r, s) for r in runs if r["suite"] == suite and (s := cell_stats(r, split, k, key))]
                    if len(measured) == 1:  # e.g. meta-train, evaluated at draw 0 only
                        only = measured[0][0]
                        cells.append(f"{cell(only, split, k, key)} ({what} {repeat_of(only, what)} only)")
                    else:
                        cells.append(repeat_cell([s for _, s in measured]) if measured else None)
                        averaged |= bool(measured)
                if averaged or all(cells):
                    label = "training seeds" if what == "seed" else "demo draws"
                    name = f"{base}, mean over {label} {', '.join(map(str, seeds))}"
                    out.setdefault(name, {})[f"{suite}/{split}"] = tuple(cells)
    return out


def repeat_groups(results: list[dict], what: str, schedule: bool) -> dict[tuple[str, tuple], list[int]]:
    """(the method's name without the repeat, its test-time schedule) -> the indices of its results. Repeats must
    share the schedule too: a bundle's own schedule is not in its label, so the name alone could pool two."""
    groups: dict[tuple[str, tuple], list[int]] = {}
    for i, r in enumerate(results):
        groups.setdefault((method_name(without_repeat(r, what), schedule), schedule_of(r)), []).append(i)
    # two results of one suite at one repeat are two things the label does not tell apart (e.g. a run and an edited
    # copy of it): not repeats of one method, so neither is averaged
    return {
        key: members
        for key, members in groups.items()
        if len({(results[i]["suite"], repeat_of(results[i], what)) for i in members}) == len(members)
    }


def repeated(results: list[dict], schedule: bool) -> set[int]:
    """The indices of results that a mean-over-repeats row stands for (another result differs from each only in
    its training seed or its demonstration draw)."""
    return {
        i
        for what in ("seed", "draw")
        for members in repeat_groups(results, what, schedule).values()
        if len({repeat_of(results[i], what) for i in members}) > 1
        for i in members
    }


def repeat_cell(stats: list[tuple[float, float]]) -> str:
    """'mean±se [each repeat's mean]' of repeats given as (mean, se) pairs."""
    means, ses = np.array([m for m, _ in stats]), np.array([se for _, se in stats])
    se = np.sqrt(np.sum(ses**2)) / len(stats)
    each = ", ".join(f"{m:.3f}" for m in means)
    return f"{means.mean():.3f} [{each}]" if np.isnan(se) else f"{means.mean():.3f}±{se:.3f} [{each}]"
