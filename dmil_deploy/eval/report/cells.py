"""Reading result files, and a table's cells from them: a split's mean of a measure over its tasks, with the
standard error over the evaluation episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def load_results(paths: list[str]) -> list[dict]:
    files = [p for path in paths for p in (sorted(Path(path).glob("*.json")) if Path(path).is_dir() else [Path(path)])]
    return [json.loads(p.read_text()) | {"file": p.name} for p in files]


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
