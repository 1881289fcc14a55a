"""The demonstration generator (dmil_deploy/deploy/generate.py) against the truth on ML45 TRAINING tasks.

For each task and seed pair (s, t) of a dedicated few-shot seed block: the scripted expert's noise-free demonstration
at s is carried to t's object and goal positions (t's scene before the hand touches it: where each object first
rests, since Meta-world's first observation holds a stale object position in some tasks) and compared with the
expert's real demonstration at t: (a) the action error (mean |d| over the xyz channels, aligned by DTW on the hand
path; and aligned by time over the shorter length), (b) open-loop success of the generated actions from t's initial
state (MimicGen's filter), beside a naive transform (`naive`), the untransformed demonstration and the real
demonstration at t replayed the same way. One thread; nothing is trained.

Usage: .venv/bin/python experiments/one-demo/generator_check.py [--tasks a,b] [--pairs 8] [--out DIR]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from dmil_deploy.deploy.generate import generate, layout_of, target_of  # noqa: E402
from dmil_deploy.deploy.generate_phases import PhaseSettings  # noqa: E402
from dmil_deploy.embodiments import SAWYER_METAWORLD  # noqa: E402
from dmil_deploy.envs.rollout import SEED_BASE, SEED_BLOCK, ExpertPolicy, run_episode  # noqa: E402

# The 16 training tasks of an earlier check of the naive transform (0.66 open-loop success over them)
FIRST_TASKS = (
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3", "button-press-topdown-v3",
    "window-open-v3", "sweep-v3", "basketball-v3", "peg-insert-side-v3", "assembly-v3", "dial-turn-v3",
    "handle-press-side-v3", "pick-place-wall-v3", "reach-wall-v3", "coffee-push-v3",
)  # fmt: skip
# Few-shot seed block 200 ([1_200_000, 1_201_000)): no evaluation or collection in this project uses it (draws use
# blocks from 0, experiments/obs-limits 30-59).
BLOCK = 200
SCALE = 100.0  # Meta-world's mocap: the hand moves by action / 100 per step
VARIANTS = {
    "generated": PhaseSettings(),
    "generated_time_ramp": PhaseSettings(ramp="time"),
    "generated_near0": PhaseSettings(near=0.0),
    "generated_near0.05": PhaseSettings(near=0.05),
    "generated_near0.2": PhaseSettings(near=0.2),
}
MOVED = 0.01


def record(adapter, seed: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """The expert's noise-free demonstration from `seed`, kept 10 steps past its first success (as collected)."""
    episode = run_episode(adapter, ExpertPolicy(adapter), seed, trim=10)
    return np.array(episode.observations), np.array(episode.actions), episode.success


def replay(adapter, seed: int, actions: np.ndarray) -> bool:
    """Open loop from `seed`'s initial state: success at any step."""
    adapter.reset(seed)
    return any(adapter.step(np.asarray(action, np.float32))[1] for action in actions[: adapter.max_steps])


def naive(obs: np.ndarray, actions: np.ndarray, obs_t0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The naive transform: the hand path offset by the object's displacement ramped linearly from 0 at the
    first step to full when the object first moves (> 1 cm), then ramped to the goal's by the last step (an object
    that never moves: ramped over the whole demonstration to the goal's or the object's displacement, whichever the
    hand ends nearer); xyz += the offset's change x 100; the gripper as it was. (new hand path, new actions)."""
    steps, hand, obj, goal = len(obs), obs[:, :3], obs[:, 4:7], obs[:, 36:39]
    d_obj, d_goal = obs_t0[4:7] - obj[0], obs_t0[36:39] - goal[0]
    moved = np.flatnonzero(np.linalg.norm(obj - obj[0], axis=1) > MOVED)
    offsets = np.zeros((steps, 3))
    ramp = np.linspace(0.0, 1.0, steps)[:, None]
    if not moved.size:
        end = d_goal if np.linalg.norm(hand[-1] - goal[0]) < np.linalg.norm(hand[-1] - obj[0]) else d_obj
        offsets = ramp * end
    else:
        c = int(moved[0])
        offsets[:c] = np.linspace(0.0, 1.0, c, endpoint=False)[:, None] * d_obj if c else offsets[:c]
        offsets[c:] = d_obj + np.linspace(0.0, 1.0, steps - c)[:, None] * (d_goal - d_obj)
    new = actions.astype(np.float64).copy()
    new[:-1, :3] += SCALE * np.diff(offsets, axis=0)
    return hand + offsets, new


def dtw_path(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The DTW alignment (index pairs) of two paths [Ta, 3], [Tb, 3] under Euclidean distance."""
    cost = np.linalg.norm(a[:, None] - b[None], axis=2)
    acc = np.full((len(a) + 1, len(b) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(a) + 1):
        row, up = acc[i], acc[i - 1]
        for j in range(1, len(b) + 1):
            row[j] = cost[i - 1, j - 1] + min(up[j], up[j - 1], row[j - 1])
    i, j, pairs = len(a), len(b), []
    while i > 0 and j > 0:
        pairs.append((i - 1, j - 1))
        step = np.argmin([acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1]])
        i, j = (i - 1, j - 1) if step == 0 else (i - 1, j) if step == 1 else (i, j - 1)
    ia, ib = np.array(pairs[::-1]).T
    return ia, ib


def errors(hand: np.ndarray, actions: np.ndarray, real_hand: np.ndarray, real_actions: np.ndarray) -> dict:
    """The xyz action error against the real demonstration (DTW on the hand path; by time over the shorter
    length) and the hand path's error under the same DTW alignment, in metres."""
    ia, ib = dtw_path(hand, real_hand)
    n = min(len(actions), len(real_actions))
    return {
        "action_err_dtw": float(np.abs(actions[ia, :3] - real_actions[ib, :3]).mean()),
        "action_err_time": float(np.abs(actions[:n, :3] - real_actions[:n, :3]).mean()),
        "hand_err_dtw_m": float(np.linalg.norm(hand[ia] - real_hand[ib], axis=1).mean()),
    }


def seeds_with_demos(adapter, count: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The first `count` seeds of the block whose expert demonstration succeeds, with it."""
    start, out = SEED_BASE["fewshot"] + SEED_BLOCK * BLOCK, []
    for seed in range(start, start + SEED_BLOCK):
        obs, actions, ok = record(adapter, seed)
        if ok:
            out.append((seed, obs, actions))
        if len(out) == count:
            break
    return out


def check_pair(adapter, layout, source, target) -> dict:
    (s, obs, actions), (t, real_obs, real_actions) = source, target
    real_hand = real_obs[:, :3]
    row = {"source": s, "target": t, "source_steps": len(actions), "target_steps": len(real_actions)}
    row["displacement_m"] = {
        "object": float(np.linalg.norm(real_obs[0, 4:7] - obs[0, 4:7])),
        "goal": float(np.linalg.norm(real_obs[0, 36:39] - obs[0, 36:39])),
    }
    for name, settings in VARIANTS.items():
        g_obs, g_actions, info = generate(obs, actions, target_of(real_obs, layout), layout, settings)
        row[name] = {"success": replay(adapter, t, g_actions), "clipped_steps": info["clipped_steps"]}
        row[name] |= errors(g_obs[:, :3].astype(np.float64), g_actions, real_hand, real_actions)
        if name == "generated":
            row["phases"] = info["phases"].spans()
    n_hand, n_actions = naive(obs, actions, real_obs[0])
    row["naive"] = {"success": replay(adapter, t, n_actions), **errors(n_hand, n_actions, real_hand, real_actions)}
    untransformed = errors(obs[:, :3], actions, real_hand, real_actions)
    row["untransformed"] = {"success": replay(adapter, t, actions), **untransformed}
    row["real"] = {"success": replay(adapter, t, real_actions)}
    return row


METHODS = (*VARIANTS, "naive", "untransformed", "real")


def summary(rows: list[dict]) -> dict:
    out: dict = {"pairs": len(rows)}
    for m in METHODS:
        out[m] = {"success": float(np.mean([r[m]["success"] for r in rows])) if rows else None}
        for key in ("action_err_dtw", "action_err_time", "hand_err_dtw_m"):
            if rows and key in rows[0][m]:
                out[m][key] = float(np.mean([r[m][key] for r in rows]))
    return out


def check_task(task: str, pairs: int) -> dict:
    from dmil_deploy.envs.metaworld.adapter import MetaworldAdapter

    adapter, start = MetaworldAdapter(task), time.perf_counter()
    layout = replace(layout_of(SAWYER_METAWORLD), act_low=adapter.act_low, act_high=adapter.act_high)
    demos = seeds_with_demos(adapter, pairs + 1)
    rows = [check_pair(adapter, layout, demos[i], demos[i + 1]) for i in range(len(demos) - 1)]
    adapter.close()
    return {"task": task, "rows": rows, "summary": summary(rows), "seconds": round(time.perf_counter() - start, 1)}


def table(results: list[dict], title: str) -> str:
    cols = ("generated", "naive", "untransformed", "real")
    lines = [f"{title}", "| task | pairs | action err gen / naive / untr. (DTW) | " + " | ".join(cols) + " |",
             "|---|---|---|" + "---|" * len(cols)]  # fmt: skip
    for res in results:
        s = res["summary"]
        err = " / ".join(f"{s[m]['action_err_dtw']:.3f}" for m in cols[:3]) if s["pairs"] else "-"
        rates = " | ".join(f"{s[m]['success']:.2f}" if s["pairs"] else "-" for m in cols)
        lines.append(f"| {res['task']} | {s['pairs']} | {err} | {rates} |")
    rows = [r for res in results for r in res["rows"]]
    s = summary(rows)
    err = " / ".join(f"{s[m]['action_err_dtw']:.3f}" for m in cols[:3])
    lines.append(f"| **all** | {s['pairs']} | {err} | " + " | ".join(f"**{s[m]['success']:.2f}**" for m in cols) + " |")
    return "\n".join(lines)


def main() -> None:
    from dmil_deploy.envs.metaworld.adapter import suite_tasks

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="", help="comma list (default: every ML45 training task, FIRST_TASKS first)")
    parser.add_argument("--pairs", type=int, default=8, help="seed pairs per task")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "generator")
    args = parser.parse_args()
    train = suite_tasks("ML45")["train"]
    tasks = args.tasks.split(",") if args.tasks else [*FIRST_TASKS, *(t for t in train if t not in FIRST_TASKS)]
    unknown = [t for t in tasks if t not in train]
    if unknown:
        raise SystemExit(f"not ML45 training tasks: {unknown} (the check never looks at meta-test tasks)")
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for task in tasks:
        results.append(check_task(task, args.pairs))
        s = results[-1]["summary"]
        print(task, results[-1]["seconds"], "s", {m: s[m]["success"] for m in METHODS}, flush=True)
        write(args.out, results, args.pairs)
    print(table(results, "all tasks"))


def write(out: Path, results: list[dict], pairs: int) -> None:
    rows = [r for res in results for r in res["rows"]]
    first = [r for res in results if res["task"] in FIRST_TASKS for r in res["rows"]]
    protocol = {"block": BLOCK, "first_seed": SEED_BASE["fewshot"] + SEED_BLOCK * BLOCK, "pairs_per_task": pairs,
                "variants": {k: vars(v) for k, v in VARIANTS.items()}}  # fmt: skip
    # "design_16": the first 16 tasks' figures, under the key the committed results have
    data = {"protocol": protocol, "overall": summary(rows), "design_16": summary(first),
            "per_task": [{k: v for k, v in r.items() if k != "rows"} for r in results]}  # fmt: skip
    (out / "summary.json").write_text(json.dumps(data, indent=1))
    (out / "pairs.json").write_text(json.dumps({r["task"]: r["rows"] for r in results}, indent=1))


if __name__ == "__main__":
    main()
