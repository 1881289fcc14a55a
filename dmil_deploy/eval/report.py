"""`dmil report`: result JSON files -> the paper's Table 1 layout in Markdown."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from dmil_deploy.algo.config import VARIANTS
from dmil_deploy.envs.kitchen.suites import SUITES as KITCHEN_SUITES
from dmil_deploy.envs.kitchen.suites import VALIDATION_SUITES as KITCHEN_VALIDATION

PAPER = {  # Table 1 of the paper (K=3): 1-shot / 3-shot success
    "DMIL (paper)": {
        "ML10/train": (0.775, 0.949),
        "ML10/test": (0.396, 0.710),
        "ML45/train": (0.590, 0.859),
        "ML45/test": (0.376, 0.640),
    },
    "MIL (paper)": {
        "ML10/train": (0.776, 0.869),
        "ML10/test": (0.361, 0.689),
        "ML45/train": (0.584, 0.745),
        "ML45/test": (0.205, 0.510),
    },
    "OptionGAIL (paper)": {
        "ML10/train": (0.455, 0.952),
        "ML10/test": (0.241, 0.640),
        "ML45/train": (0.506, 0.715),
        "ML45/test": (0.220, 0.481),
    },
}
COLUMNS = ["ML10/train", "ML10/test", "ML45/train", "ML45/test"]

PAPER_KITCHEN = {  # Table 2 of the paper (K=4): sub-tasks completed per episode, mean ± std, on each unseen task
    "FIST-no-FT (paper)": {
        "Kitchen-TopBurner": "2.0±0.0",
        "Kitchen-Microwave": "0.0±0.0",
        "Kitchen-Kettle": "1.0±0.0",
        "Kitchen-SlideCabinet": "2.0±0.0",
    },
    "SPiRL (paper)": {
        "Kitchen-TopBurner": "2.1±0.48",
        "Kitchen-Microwave": "2.3±0.49",
        "Kitchen-Kettle": "1.9±0.29",
        "Kitchen-SlideCabinet": "3.3±0.38",
    },
    "DMIL (paper)": {
        "Kitchen-TopBurner": "1.5±0.48",
        "Kitchen-Microwave": "2.35±0.39",
        "Kitchen-Kettle": "3.15±0.22",
        "Kitchen-SlideCabinet": "2.95±0.44",
    },
}

FIST_KITCHEN = {  # FIST with its future-state conditioning and fine-tuning, from its README (its own evaluator and
    # demonstration count, so not the paper's protocol); the paper's FIST row is FIST-no-FT
    "FIST (its README)": {
        "Kitchen-TopBurner": "3.6",
        "Kitchen-Microwave": "2.3",
        "Kitchen-Kettle": "3.5",
        "Kitchen-SlideCabinet": "4.0",
    },
}

KITCHEN_SPLITS = {**KITCHEN_SUITES, **KITCHEN_VALIDATION}  # the paper's four, then the validation splits


def method_name(result: dict, schedule: bool = False) -> str:
    """The row label: the variant, its non-default settings, and (always with `schedule`, otherwise only when the
    evaluation overrode it) the test-time adaptation schedule."""
    cfg = result["train_config"]
    variant = VARIANTS[cfg["variant"]]
    name = variant.label
    extras = []
    one_skill = "num_skills" in variant.fixes  # K = 1: no K to report, and no skills to keep continuous
    if not one_skill and cfg["num_skills"] != 3:
        extras.append(f"K={cfg['num_skills']}")
    if cfg["continuity"] == 0 and not one_skill:
        extras.append("no continuity")
    if cfg.get("seed", 0) != 0:
        extras.append(f"training seed {cfg['seed']}")
    ev = result.get("eval_config", {})
    if ev.get("draw", 0) != 0:
        extras.append(f"demo draw {ev['draw']}")
    overrides = adapt_overrides(ev)
    if schedule or "steps" in overrides or "lr" in overrides:
        steps, lr = schedule_of(result)
        extras.append(f"test-time {steps} steps, lr {lr:g}")
    if "levels" in overrides:
        extras.append({"both": "test-time HI+LI", "high": "test-time HI only", "low": "test-time LI only"}[
            overrides["levels"]])  # fmt: skip
    return name + (f" ({', '.join(extras)})" if extras else "")


def adapt_overrides(config: dict) -> dict:
    """The adaptation settings a recorded evaluation or held-out config gave, in either shape: `adapt` (a nested
    AdaptSettings) or, in results written before it, `adapt_steps` / `adapt_lr` / `adapt_levels`."""
    if "adapt" in config:
        return {k: v for k, v in config["adapt"].items() if v is not None}
    return {k.removeprefix("adapt_"): v for k, v in config.items() if k.startswith("adapt_") and v is not None}


def schedule_of(result: dict) -> tuple[int, float]:
    done = result["per_task"][0]["adaptation"]
    return int(done["steps"]), float(done["lr"])


def first_episodes(result: dict, n: int | None) -> dict:
    """The result as if evaluated with `n` episodes per task: evaluation seeds are fixed and adaptation is
    deterministic, so the first n episodes of a longer evaluation are exactly what a shorter one runs."""
    if n is None or "heldout_config" in result:  # held-out errors have no episodes to cut
        return result
    rows = []
    for r in result["per_task"]:
        if len(r["episodes"]) < n:
            raise ValueError(f"{result['checkpoint']}: {r['task']} has {len(r['episodes'])} episodes, fewer than {n}")
        eps = r["episodes"][:n]
        rows.append(
            r | {"episodes": eps, **{k: float(np.mean([e[k] for e in eps])) for k in ("success", "success_300")}}
        )
    return result | {"per_task": rows}


def value(row: dict, key: str) -> float | None:
    """A task's or an episode's `key`: success, success_300, or one of the measures beyond success (`score`; a
    task's score also has best5_<name>, which its episodes do not)."""
    found = row[key] if key in row else row.get("score", {}).get(key)
    return None if found is None else float(found)


def split_rows(result: dict, split: str, k: int) -> list[dict]:
    names = set(result.get("splits", {}).get(split, []))
    return [r for r in result["per_task"] if r["task"] in names and r["k"] == k]


ORDER = list(VARIANTS)  # the registry's order: DMIL, the baselines, the ablations


def unique_names(results: list[dict], schedule: bool = False) -> list[str]:
    """Each result's row label; two results of one suite with the same label (e.g. one method in two observation
    layouts) are told apart by their file names rather than one silently replacing the other."""
    names = [method_name(r, schedule) for r in results]
    count = Counter((n, r["suite"]) for n, r in zip(names, results, strict=True))
    return [
        f"{n} [{r['file']}]" if count[(n, r["suite"])] > 1 and "file" in r else n
        for n, r in zip(names, results, strict=True)
    ]


def row_order(result: dict) -> tuple:
    """DMIL, then the baselines, then the ablations; within a variant K=3 first, then by K, continuity, seed and
    demonstration draw."""
    cfg = result["train_config"]
    k = cfg["num_skills"]
    draw = result.get("eval_config", {}).get("draw", 0)
    return (ORDER.index(cfg["variant"]), k != 3, k, -cfg["continuity"], cfg.get("seed", 0), draw)


def cell_stats(result: dict, split: str, k: int, key: str) -> tuple[float, float] | None:
    """Mean of `key` over the split's tasks, and its standard error over all evaluation episodes (nan for a
    measure episodes do not have, e.g. a best-5 mean)."""
    rows = [r for r in split_rows(result, split, k) if value(r, key) is not None]
    if not rows:
        return None
    per_episode = [v for r in rows for e in r["episodes"] if (v := value(e, key)) is not None]
    se = float(np.std(per_episode) / np.sqrt(len(per_episode))) if per_episode else float("nan")
    return float(np.mean([value(r, key) for r in rows])), se


def cell(result: dict, split: str, k: int, key: str) -> str | None:
    stats = cell_stats(result, split, k, key)
    if stats is None:
        return None
    return f"{stats[0]:.3f}" if np.isnan(stats[1]) else f"{stats[0]:.3f}±{stats[1]:.3f}"


def difference_table(results: list[dict], versus: str, key: str = "success") -> str:
    """Each method's mean minus the `versus` variant's, per suite, split and k, with the standard error of the
    difference (the two evaluations' episodes are independent: sqrt(se_a^2 + se_b^2)); '+' marks a cell where the
    method is ahead."""
    if versus not in VARIANTS:
        raise ValueError(f"unknown variant {versus!r}; choose one of {sorted(VARIANTS)}")
    label = VARIANTS[versus].label
    lines = [f"| suite / split | method | minus {label}, 1-shot | minus {label}, 3-shot |", "|---|---|---|---|"]
    runs = [r for r in results if "heldout_config" not in r]
    for suite in sorted({r["suite"] for r in runs}):
        bases = [r for r in runs if r["suite"] == suite and method_name(r) == label]
        if len(bases) != 1:
            continue  # no unique plain run of the variant to compare with on this suite
        others = sorted((r for r in runs if r["suite"] == suite and r is not bases[0]), key=row_order)
        for split in ("train", "test"):
            for r, name in zip(others, unique_names(others), strict=True):
                diffs = [_difference(r, bases[0], split, k, key) for k in (1, 3)]
                if any(diffs):
                    lines.append(f"| {suite} meta-{split} | {name} | {diffs[0] or '—'} | {diffs[1] or '—'} |")
    if len(lines) == 2:
        raise ValueError(f"no suite has exactly one plain {label} result to compare with")
    return "\n".join(lines)


def _difference(result: dict, base: dict, split: str, k: int, key: str) -> str | None:
    a, b = cell_stats(result, split, k, key), cell_stats(base, split, k, key)
    if a is None or b is None:
        return None
    return f"{a[0] - b[0]:+.3f}±{np.hypot(a[1], b[1]):.3f}"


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


def tables(
    results: list[dict],
    key: str = "success",
    schedule: bool = False,
    episodes: int | None = None,
    with_paper: bool = True,
    means_only: bool = False,
) -> str:
    """The Meta-world table (beside the paper's rows, unless rows are labelled by schedule), then one table for
    each other suite (e.g. Panda5). `means_only`: a method repeated over seeds or draws shows its mean row only."""
    heldout = [r for r in results if "heldout_config" in r]
    results = [first_episodes(r, episodes) for r in results if "heldout_config" not in r]
    if schedule:  # one method's rows together, in order of their schedule
        results.sort(key=lambda r: (method_name({**r, "eval_config": {}}), *schedule_of(r)))
    metaworld = [r for r in results if r["suite"] in ("ML10", "ML45")]
    kitchen = [r for r in results if r["suite"] in KITCHEN_SPLITS]
    paper = PAPER if with_paper and not schedule else {}
    out = [table(metaworld, key, paper=paper, schedule=schedule, means_only=means_only)] if metaworld or not (
        results or heldout) else []  # fmt: skip
    if kitchen:
        out.append(kitchen_table(kitchen, key, with_paper and not schedule, means_only))
    for suite in sorted({r["suite"] for r in results} - {"ML10", "ML45", *KITCHEN_SPLITS}):
        out.append(
            table([r for r in results if r["suite"] == suite], key, [f"{suite}/train", f"{suite}/test"], {}, schedule)
        )
    if heldout:
        out.append(heldout_table(heldout))
    return "\n\n".join(out)


def table(
    results: list[dict],
    key: str = "success",
    columns: list[str] = COLUMNS,
    paper: dict = PAPER,
    schedule: bool = False,
    means_only: bool = False,
) -> str:
    """Cells: mean success over the tasks ± its standard error over the evaluation episodes."""
    rows: dict[str, dict[str, tuple]] = {}
    ordered = sorted(results, key=row_order)
    hidden = repeated(ordered, schedule) if means_only else set()
    for i, (r, name) in enumerate(zip(ordered, unique_names(ordered, schedule), strict=True)):
        if i in hidden:
            continue
        for split in ("train", "test"):
            one, three = cell(r, split, 1, key), cell(r, split, 3, key)
            if one or three:
                rows.setdefault(name, {})[f"{r['suite']}/{split}"] = (one, three)
    rows |= repeat_rows(results, key, schedule, "seed") | repeat_rows(results, key, schedule, "draw")
    if not paper:  # without the paper's rows, only the columns something was measured for
        columns = [c for c in columns if any(c in cells for cells in rows.values())] or columns
    header = "| method | " + " | ".join(f"{c.replace('/', ' meta-')} 1-shot / 3-shot" for c in columns) + " |"
    lines = [header, "|---" * (len(columns) + 1) + "|"]
    fmt = lambda v: "—" if v is None else (v if isinstance(v, str) else f"{v:.3f}")  # noqa: E731
    for name, cells in [*rows.items(), *paper.items()]:
        vals = [f"{fmt(cells[c][0])} / {fmt(cells[c][1])}" if c in cells else "not run" for c in columns]
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def kitchen_table(results: list[dict], key: str, with_paper: bool = True, means_only: bool = False) -> str:
    """The paper's Table 2 layout: one row per unseen task (its suite), one column per method, 1-shot / 3-shot,
    then a column per method repeated over draws or seeds (their mean), then the paper's columns (its Table 2, one
    shot; mean ± std over its rollouts, where ours give the standard error) and FIST's own."""
    ordered = sorted(results, key=row_order)
    hidden = repeated(ordered, False) if means_only else set()
    by_name: dict[str, dict[str, str]] = {}
    for i, (r, name) in enumerate(zip(ordered, unique_names(ordered), strict=True)):
        cells = [cell(r, "test", k, key) for k in (1, 3)]
        if any(cells) and i not in hidden:
            by_name.setdefault(name, {})[r["suite"]] = " / ".join(c or "—" for c in cells)
    repeats = repeat_rows(ordered, key, False, "seed") | repeat_rows(ordered, key, False, "draw")
    for name, cells in repeats.items():
        for column, pair in cells.items():
            suite, split = column.rsplit("/", 1)
            if split == "test":
                by_name.setdefault(name, {})[suite] = " / ".join(c or "—" for c in pair)
    names = list(by_name)
    published = any(r["suite"] in KITCHEN_SUITES for r in results)
    paper = PAPER_KITCHEN | FIST_KITCHEN if with_paper and published else {}
    header = "| unseen task | " + " | ".join([*(f"{n} 1-shot / 3-shot" for n in names), *paper]) + " |"
    lines = [header, "|---" * (len(names) + len(paper) + 1) + "|"]
    for suite, unseen in KITCHEN_SPLITS.items():
        if not any(suite in cells for cells in by_name.values()):
            continue
        task = ", ".join(f"**{n}**" if n == unseen.excluded else n for n in unseen.order)
        vals = [by_name.get(n, {}).get(suite, "not run") for n in names] + [p.get(suite, "—") for p in paper.values()]
        lines.append(f"| {task} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def heldout_table(results: list[dict]) -> str:
    """`dmil heldout` results: held-out action MSE (normalised units) by method and test-time schedule."""

    def steps_of(r: dict) -> int:
        return adapt_overrides(r["heldout_config"]).get("steps", r["train_config"]["adapt"]["steps"])

    results = sorted(results, key=lambda r: (method_name(r), steps_of(r)))
    summaries = [{f"{r['suite']} {c}": v for c, v in r["summary"].items()} for r in results]
    columns = sorted({c for sm in summaries for c in sm}, key=lambda c: (c.split()[0], " train/" not in c, c))
    lines = ["| method | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for r, sm in zip(results, summaries, strict=True):
        name = f"{method_name(r)} (test-time {steps_of(r)} steps)"
        vals = [f"{sm[c]:.3f}" if c in sm else "—" for c in columns]
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def per_task_table(results: list[dict], suite: str, key: str = "success") -> str:
    """One row per task of `suite` (its split beside it), one column per method: success 1-shot / 3-shot."""
    results = sorted((r for r in results if r["suite"] == suite), key=row_order)
    if not results:
        raise ValueError(f"no results for suite {suite!r}")
    names = unique_names(results)
    split_of = {t: s for r in results for s, ts in r.get("splits", {}).items() for t in ts}
    tasks = sorted(split_of, key=lambda t: (split_of[t] != "train", t))
    lines = ["| task | split | " + " | ".join(names) + " |", "|---" * (len(names) + 2) + "|"]
    for task in tasks:
        cells = []
        for r in results:
            by_k = {row["k"]: value(row, key) for row in r["per_task"] if row["task"] == task}
            cells.append(" / ".join("—" if by_k.get(k) is None else f"{by_k[k]:.2f}" for k in (1, 3)))
        lines.append(f"| {task.removesuffix('-v3')} | {split_of[task]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def runs_table(results: list[dict]) -> str:
    """One line per result file: what was trained, for how long, and with which code."""
    lines = ["| result | method | suite | steps | train (s) | eval (s) | code |", "|---|---|---|---|---|---|---|"]
    for r in results:
        if "heldout_config" in r:
            continue
        train = f"{r['train_seconds']:.0f}" if r.get("train_seconds") else "—"
        lines.append(
            f"| {r.get('file', '?')} | {method_name(r)} | {r['suite']} | {r['train_step']} | {train} | "
            f"{r['eval_seconds']:.0f} | {r.get('code_version', '?')} |"
        )
    return "\n".join(lines)


def load_results(paths: list[str]) -> list[dict]:
    files = [p for path in paths for p in (sorted(Path(path).glob("*.json")) if Path(path).is_dir() else [Path(path)])]
    return [json.loads(p.read_text()) | {"file": p.name} for p in files]
