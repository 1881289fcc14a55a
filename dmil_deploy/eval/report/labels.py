"""A result's row label (its variant and the settings that tell it apart) and the rows' order."""

from __future__ import annotations

from collections import Counter

from dmil_deploy.algo.config import VARIANTS

ORDER = list(VARIANTS)  # the registry's order: DMIL, the baselines, the ablations
# `dmil evaluate --playback`: the demonstration itself with no learning, the bar the methods must clear
PLAYBACK_LABELS = {"replay": "demonstration replayed (no learning)", "lookup": "nearest-state lookup (no learning)"}


def method_name(result: dict, schedule: bool = False) -> str:
    """The row label: the variant, its non-default settings, and (always with `schedule`, otherwise only when the
    evaluation overrode it) the test-time adaptation schedule."""
    cfg = result["train_config"]
    ev = result.get("eval_config", {})
    if ev.get("playback"):  # the checkpoint's weights played no part: no variant, no schedule
        draw = ev.get("draw", 0)
        return PLAYBACK_LABELS[ev["playback"]] + (f" (demo draw {draw})" if draw else "")
    variant = VARIANTS[cfg["variant"]]
    name = variant.label
    extras = []
    one_skill = "num_skills" in variant.fixes  # K = 1: no K to report, and no skills to keep continuous
    if not one_skill and cfg["num_skills"] != 3:
        extras.append(f"K={cfg['num_skills']}")
    if cfg["continuity"] == 0 and not one_skill:
        extras.append("no continuity")
    extras += training_options(cfg)
    if cfg.get("seed", 0) != 0:
        extras.append(f"training seed {cfg['seed']}")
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


def training_options(cfg: dict) -> list[str]:
    """The options beyond the paper's recipe a training config turned on (configs written before them have none)."""
    out = [f"{cfg['inner_demos']} inner demo(s)"] if cfg.get("inner_demos") else []
    out += [f"{cfg['inner_generate']} generated inner"] if cfg.get("inner_generate") else []
    out += ["untouched randomised"] if cfg.get("randomize_untouched") else []
    out += [f"future H={cfg['future_horizon']}"] if cfg.get("future_horizon") else []
    out += [f"differences {' '.join(cfg['obs_differences'])}"] if cfg.get("obs_differences") else []
    return out


def adapt_overrides(config: dict) -> dict:
    """The adaptation settings a recorded evaluation or held-out config gave, in either shape: `adapt` (a nested
    AdaptSettings) or, in results written before it, `adapt_steps` / `adapt_lr` / `adapt_levels`."""
    if "adapt" in config:
        return {k: v for k, v in config["adapt"].items() if v is not None}
    return {k.removeprefix("adapt_"): v for k, v in config.items() if k.startswith("adapt_") and v is not None}


def schedule_of(result: dict) -> tuple[int, float]:
    done = result["per_task"][0]["adaptation"]
    if "playback" in done:  # no adaptation: no schedule
        return 0, 0.0
    return int(done["steps"]), float(done["lr"])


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
    ev = result.get("eval_config", {})
    draw = ev.get("draw", 0)
    if ev.get("playback"):  # after every method
        return (len(ORDER) + list(PLAYBACK_LABELS).index(ev["playback"]), False, 0, 0, 0, draw)
    return (ORDER.index(cfg["variant"]), k != 3, k, -cfg["continuity"], cfg.get("seed", 0), draw)
