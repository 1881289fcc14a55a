"""The report's Markdown tables: Meta-world beside the paper's Table 1, Kitchen in its Table 2 layout, one table
for each other suite, held-out errors, per task, differences from a baseline, and the runs."""

from __future__ import annotations

import numpy as np

from dmil_deploy.algo.config import VARIANTS
from dmil_deploy.eval.report.cells import cell, cell_stats, first_episodes, value
from dmil_deploy.eval.report.labels import adapt_overrides, method_name, row_order, schedule_of, unique_names
from dmil_deploy.eval.report.paper import COLUMNS, FIST_KITCHEN, KITCHEN_SPLITS, KITCHEN_SUITES, PAPER, PAPER_KITCHEN
from dmil_deploy.eval.report.repeats import repeat_rows, repeated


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
        columns = [f"{suite}/train", f"{suite}/test"]
        suite_results = [r for r in results if r["suite"] == suite]
        out.append(table(suite_results, key, columns, paper={}, schedule=schedule, means_only=means_only))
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
