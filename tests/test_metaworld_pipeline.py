"""A smoke run of the Meta-world chain on two tasks: collect, train, evaluate (real MuJoCo simulations)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.format import load_split, read_task_file, write_task_file
from dmil_deploy.envs.collect import CollectConfig, collect
from dmil_deploy.envs.metaworld.adapter import MetaworldAdapter, suite_tasks
from dmil_deploy.envs.rollout import SEED_BASE, SEED_BLOCK, SEED_RANGE, expert_demos

pytestmark = pytest.mark.sim

pytest.importorskip("metaworld")
TASKS = "reach-v3,button-press-topdown-v3"


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    root = tmp_path_factory.mktemp("mw") / "two"
    cfg = CollectConfig(suite=TASKS, out=str(root), demos_per_task=4, fewshot_per_task=2, workers=1)
    return root, collect(cfg, progress=False)


def test_collection_files_manifest_and_disjoint_seeds(suite) -> None:
    root, manifest = suite
    assert manifest["obs_dim"] == 39 and manifest["act_dim"] == 4 and manifest["control_rate_hz"] == 80.0
    assert set(manifest["tasks"]) == set(TASKS.split(","))
    seeds = {}
    for split in ("train", "fewshot"):
        data = load_split(root, split)
        assert sorted(data) == sorted(TASKS.split(","))
        for task, demos in data.items():
            assert len(demos) == (4 if split == "train" else 2)
            assert all(d.observations.shape[1] == 39 and d.actions.shape[1] == 4 for d in demos)
            assert all(d.info["success_step"] >= 0 for d in demos)  # only successes kept
            assert all(len(d) <= d.info["success_step"] + 11 for d in demos)  # trimmed 10 steps after success
            seeds.setdefault(split, set()).update(d.info["seed"] for d in demos)
            assert 0 < manifest["tasks"][task]["expert_success_rate"] <= 1
    lo, hi = SEED_BASE["train"], SEED_BASE["train"] + SEED_RANGE
    assert all(lo <= s < hi for s in seeds["train"])
    lo, hi = SEED_BASE["fewshot"], SEED_BASE["fewshot"] + SEED_RANGE
    assert all(lo <= s < hi for s in seeds["fewshot"])
    assert not seeds["train"] & seeds["fewshot"] and SEED_BASE["eval"] >= SEED_BASE["fewshot"] + SEED_RANGE


def test_collection_resumes_without_redoing_work(suite) -> None:
    root, manifest = suite
    before = (root / "train" / "reach-v3.npz").read_bytes()
    again = collect(
        CollectConfig(suite=TASKS, out=str(root), demos_per_task=4, fewshot_per_task=2, workers=1), progress=False
    )
    assert again["tasks"] == manifest["tasks"]
    assert (root / "train" / "reach-v3.npz").read_bytes() == before


def test_demo_file_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    demos = [
        Demo(rng.normal(size=(n, 39)), rng.uniform(-1, 1, (n, 4)), {"seed": 10 + n, "success_step": n - 3})
        for n in (5, 9, 3)
    ]
    write_task_file(tmp_path / "t.npz", demos)
    back = read_task_file(tmp_path / "t.npz")
    assert len(back) == 3
    for a, b in zip(demos, back, strict=True):
        assert np.array_equal(a.observations, b.observations) and np.array_equal(a.actions, b.actions)
        assert (a.info["seed"], a.info["success_step"]) == (b.info["seed"], b.info["success_step"])
    with np.load(tmp_path / "t.npz", allow_pickle=False) as f:  # plain numpy, no pickle
        assert set(f.files) == {"observations", "actions", "episode_ends", "seeds", "success_steps"}


def test_success_filter_drops_failures() -> None:
    adapter = MetaworldAdapter("button-press-topdown-v3")
    ok, _, _ = expert_demos(adapter, range(1), 1, noise=0.1, trim=10)
    assert len(ok) == 1
    adapter.max_steps = 5  # far too short to press the button: the episode fails and is dropped
    failed, _, steps = expert_demos(adapter, range(1), 1, noise=0.1, trim=10)
    assert failed == [] and steps == 5
    adapter.close()


def test_official_splits() -> None:
    ml10 = suite_tasks("ML10")
    assert len(ml10["train"]) == 10 and ml10["test"] == [
        "drawer-open-v3",
        "door-close-v3",
        "shelf-place-v3",
        "sweep-into-v3",
        "lever-pull-v3",
    ]
    assert suite_tasks("ML45")["test"] == [
        "bin-picking-v3",
        "box-close-v3",
        "hand-insert-v3",
        "door-lock-v3",
        "door-unlock-v3",
    ]
    with pytest.raises(ValueError, match="unknown Meta-world task"):
        suite_tasks("reach-v2")


def test_train_and_evaluate_commands(suite, tmp_path) -> None:
    root, _ = suite
    ckpt, out = tmp_path / "ckpt", tmp_path / "result.json"
    dmil = [sys.executable, "-m", "dmil_deploy.cli"]
    train = subprocess.run(
        [
            *dmil,
            "train",
            "--data",
            str(root),
            "--out",
            str(ckpt),
            "--steps",
            "3",
            "--hidden",
            "32",
            "--tasks-per-step",
            "2",
            "--window",
            "40",
            "--adapt-steps",
            "3",
        ],
        capture_output=True,
        text=True,
    )
    assert train.returncode == 0, train.stderr
    ev = subprocess.run(
        [
            *dmil,
            "evaluate",
            str(ckpt),
            "--data",
            str(root),
            "--out",
            str(out),
            "--episodes",
            "2",
            "--shots",
            "1,2",
            "--max-steps",
            "60",
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
    )
    assert ev.returncode == 0, ev.stderr
    result = json.loads(out.read_text())
    assert set(result["summary"]) == {"train/1-shot", "train/2-shot"}
    assert len(result["per_task"]) == 4 and result["variant"] == "dmil" and result["train_step"] == 3
    for row in result["per_task"]:
        assert len(row["episodes"]) == 2 and 0.0 <= row["success"] <= 1.0
        assert all(SEED_BASE["eval"] <= e["seed"] < SEED_BASE["eval"] + SEED_RANGE for e in row["episodes"])
        assert len(row["demo_seeds"]) == row["k"] and row["adaptation"]["steps"] == 3
    # each episode's distance from the demonstrations it adapted on: its object and goal against the nearest one's
    row = result["per_task"][0]
    demos = [d for d in read_task_file(root / "fewshot" / f"{row['task']}.npz") if d.info["seed"] in row["demo_seeds"]]
    scene = np.r_[4:7, 36:39]  # obj1_pos, goal_pos
    adapter = MetaworldAdapter(row["task"])
    for e in row["episodes"]:
        start = np.asarray(adapter.reset(e["seed"]), np.float64)[scene]
        nearest = min(np.linalg.norm(np.asarray(d.observations[0], np.float64)[scene] - start) for d in demos)
        assert e["demo_distance"] == pytest.approx(nearest, abs=1e-6) and e["demo_distance"] > 0
    adapter.close()
    assert "code_version" in result and result["train_seconds"] > 0
    # The test-time schedule can be overridden per evaluation (the schedule study in docs/results/metaworld.md)
    # and is recorded.
    ev = subprocess.run(
        [*dmil, "evaluate", str(ckpt), "--data", str(root), "--out", str(tmp_path / "override.json"), "--episodes",
         "1", "--shots", "1", "--max-steps", "20", "--workers", "1", "--adapt-steps", "1", "--adapt-lr", "0.02",
         "--tasks", result["per_task"][0]["task"], "--eval-block", "2"],
        capture_output=True,
        text=True,
    )  # fmt: skip
    assert ev.returncode == 0, ev.stderr
    override = json.loads((tmp_path / "override.json").read_text())
    assert override["eval_config"]["adapt"]["steps"] == 1 and override["eval_config"]["adapt"]["lr"] == 0.02
    assert {(r["adaptation"]["steps"], r["adaptation"]["lr"]) for r in override["per_task"]} == {(1, 0.02)}
    # ... as can the tasks (a validation set) and the block of evaluation seeds
    assert [r["task"] for r in override["per_task"]] == [result["per_task"][0]["task"]]
    assert override["per_task"][0]["episodes"][0]["seed"] == SEED_BASE["eval"] + 2 * SEED_BLOCK
    # the demonstration played back with no learning, on the same demonstrations and episodes, labelled as such
    played = subprocess.run(
        [*dmil, "evaluate", str(ckpt), "--data", str(root), "--out", str(tmp_path / "lookup.json"), "--episodes",
         "1", "--shots", "1", "--max-steps", "20", "--workers", "1", "--playback", "lookup",
         "--tasks", result["per_task"][0]["task"]],
        capture_output=True,
        text=True,
    )  # fmt: skip
    assert played.returncode == 0, played.stderr
    lookup = json.loads((tmp_path / "lookup.json").read_text())
    assert lookup["per_task"][0]["adaptation"] == {"playback": "lookup"}
    assert lookup["per_task"][0]["demo_seeds"] == result["per_task"][0]["demo_seeds"]  # the same demonstration
    from dmil_deploy.eval.report import method_name

    assert method_name(lookup) == "nearest-state lookup (no learning)"
    held = subprocess.run(
        [*dmil, "heldout", str(ckpt), "--data", str(root), "--out", str(tmp_path / "heldout.json"), "--shots", "0,1",
         "--draws", "2"],
        capture_output=True,
        text=True,
    )  # fmt: skip
    assert held.returncode == 0, held.stderr
    heldout = json.loads((tmp_path / "heldout.json").read_text())
    assert set(heldout["summary"]) == {"train/0-shot", "train/1-shot"}
    assert sorted(len(r["per_draw"]) for r in heldout["per_task"]) == [1, 1, 2, 2]  # 0-shot needs no draws
    assert all(np.isfinite(r["mse"]) and r["mse"] >= 0 for r in heldout["per_task"])
    held_report = subprocess.run([*dmil, "report", str(tmp_path / "heldout.json")], capture_output=True, text=True)
    assert held_report.returncode == 0 and "| DMIL (test-time 3 steps) |" in held_report.stdout
    assert "train/0-shot" in held_report.stdout and "(paper)" not in held_report.stdout
    report = subprocess.run([*dmil, "report", str(out)], capture_output=True, text=True)
    assert report.returncode == 0 and "| DMIL |" in report.stdout
    assert "DMIL (paper)" not in report.stdout  # the paper's rows stand beside ML10/ML45 results only


def test_report_of_the_committed_results() -> None:
    """docs/results/*.json -> the paper's layout for Meta-world (with its rows) and a table per other suite."""
    from pathlib import Path

    from dmil_deploy.eval.report import load_results, tables

    out = tables(load_results([str(Path(__file__).parent.parent / "docs" / "results")]))
    assert "| DMIL (paper) | 0.775 / 0.949 |" in out and "ML10 meta-test 1-shot / 3-shot" in out
    assert "Panda9 meta-train 1-shot / 3-shot" in out and "±" in out


def test_report_puts_kitchen_validation_splits_in_the_kitchen_table() -> None:
    """A validation split's result is a row of the Kitchen table (its excluded object in bold), with no paper cell."""
    from pathlib import Path

    from dmil_deploy.eval.report import load_results, tables

    root = Path(__file__).parent.parent
    paper_split = root / "docs" / "results" / "kitchen" / "Kitchen-TopBurner-dmil.json"
    validation = root / "experiments" / "kitchen-validation" / "results" / "Kitchen-Val-BottomBurner-dmil-draw0.json"
    out = tables(load_results([str(paper_split), str(validation)]), key="completed_any_order")
    rows = {line.split(" | ")[0]: line for line in out.splitlines()}
    val_row = rows["| **bottom burner**, top burner, light switch, slide cabinet"]
    assert val_row.endswith("| — | — | — |") and "±" in val_row  # ours measured, the paper's columns empty
    assert "| microwave, kettle, **top burner**, light switch | " in out and "FIST" in out


def test_kitchen_table_averages_demo_draws_and_shows_fist_beside_the_paper() -> None:
    """Two draws of one run at one schedule: one column of their mean (each draw's beside it), the draws' own
    columns left out with --means-only; FIST's own numbers stand beside the paper's."""
    from pathlib import Path

    from dmil_deploy.eval.report import cell_stats, load_results, tables

    final = Path(__file__).parent.parent / "docs" / "results" / "kitchen" / "final"
    results = load_results([str(final / f"Kitchen-TopBurner-dmil-draw{d}.json") for d in (0, 1)])
    out = tables(results, key="completed_any_order", means_only=True)
    header, _, row = out.splitlines()
    assert "mean over demo draws 0, 1 1-shot / 3-shot" in header and "FIST (its README)" in header
    assert "demo draw 1)" not in header  # the draw's own column is hidden
    ones = [cell_stats(r, "test", 1, "completed_any_order")[0] for r in results]
    assert f"{sum(ones) / 2:.3f}±" in row and f"[{ones[0]:.3f}, {ones[1]:.3f}]" in row and row.endswith("| 3.6 |")
    copy = results[0] | {"file": "an-edited-copy.json"}  # one label, one suite, one draw twice: not repeats
    header = tables([*results, copy], key="completed_any_order", means_only=True).splitlines()[0]
    assert "mean over demo draws" not in header and "[an-edited-copy.json]" in header


def test_report_by_schedule_on_the_first_episodes() -> None:
    """`dmil report --schedule --episodes N`: rows labelled by test-time schedule, cells from the first N episodes."""
    from pathlib import Path

    from dmil_deploy.eval.report import first_episodes, load_results, tables

    results = load_results([str(Path(__file__).parent.parent / "docs" / "results" / "ml10-dmil.json")])
    out = tables(results, schedule=True, episodes=3)
    assert "| DMIL (test-time 50 steps, lr 0.05) |" in out and "(paper)" not in out
    row = results[0]["per_task"][0]
    cut = first_episodes(results[0], 3)["per_task"][0]
    assert cut["episodes"] == row["episodes"][:3]
    assert cut["success"] == sum(e["success"] for e in row["episodes"][:3]) / 3
    with pytest.raises(ValueError, match="fewer than 21"):
        first_episodes(results[0], 21)


def test_per_task_table_of_the_committed_results() -> None:
    from pathlib import Path

    from dmil_deploy.eval.report import load_results, per_task_table

    results = load_results([str(Path(__file__).parent.parent / "docs" / "results" / "ml10-dmil.json")])
    out = per_task_table(results, "ML10")
    assert out.count("| train |") == 10 and out.count("| test |") == 5 and "| lever-pull | test |" in out
    with pytest.raises(ValueError, match="no results for suite 'ML45'"):
        per_task_table(results, "ML45")


def test_per_task_table_of_an_episode_measure() -> None:
    """Kitchen's sub-task counts per task: each cell is the mean of the task's episodes' measure."""
    from pathlib import Path

    from dmil_deploy.eval.report import load_results, per_task_table

    path = Path(__file__).parent.parent / "docs" / "results" / "kitchen" / "bundle" / "Kitchen-all-dmil.json"
    result = load_results([str(path)])[0]
    out = per_task_table([result], "Kitchen", "completed_any_order")
    for row in result["per_task"]:
        mean = sum(e["score"]["completed_any_order"] for e in row["episodes"]) / len(row["episodes"])
        assert f"| {row['task']} | test |" in out and f"{mean:.2f}" in out


def test_report_averages_training_seeds() -> None:
    """Two training seeds of one method: a row per seed and a row with the mean over seeds and each seed's value."""
    import copy
    from pathlib import Path

    from dmil_deploy.eval.report import cell, cell_stats, load_results, tables

    seed0 = load_results([str(Path(__file__).parent.parent / "docs" / "results" / "ml10-dmil.json")])[0]
    seed1 = copy.deepcopy(seed0)
    seed1["train_config"]["seed"] = 1
    for row in seed1["per_task"]:
        row["success"] = 1.0
    out = tables([seed0, seed1])
    mean_test_1 = (sum(r["success"] for r in seed0["per_task"] if r["k"] == 1 and r["task"] in
                       seed0["splits"]["test"]) / 5 + 1.0) / 2  # fmt: skip
    assert "| DMIL (training seed 1) | 1.000" in out
    assert "| DMIL, mean over training seeds 0, 1 |" in out and f"{mean_test_1:.3f}±" in out
    # the mean's standard error, from the two evaluations' own (independent episodes)
    se0, se1 = (cell_stats(r, "test", 1, "success")[1] for r in (seed0, seed1))
    assert f"{mean_test_1:.3f}±{(se0**2 + se1**2) ** 0.5 / 2:.3f} [" in out
    # each seed's value in the label's order (seed 0 first), whichever order the files come in
    assert f"[{2 * mean_test_1 - 1:.3f}, 1.000]" in tables([seed1, seed0])
    draw1 = copy.deepcopy(seed0)
    draw1["eval_config"]["draw"] = 1
    out = tables([seed0, draw1])
    assert "| DMIL (demo draw 1) |" in out and "| DMIL, mean over demo draws 0, 1 |" in out
    # a split evaluated at one draw only gives that draw's cell, and says so, in the mean row
    draw1["splits"] = {"test": seed0["splits"]["test"]}
    draw1["per_task"] = [r for r in draw1["per_task"] if r["task"] in seed0["splits"]["test"]]
    mean_row = next(line for line in tables([seed0, draw1]).splitlines() if "mean over demo draws" in line)
    train_1, train_3 = (cell(seed0, "train", k, "success") for k in (1, 3))
    assert mean_row.startswith(
        f"| DMIL, mean over demo draws 0, 1 | {train_1} (draw 0 only) / {train_3} (draw 0 only) | 0."
    )
    # draws adapted with different schedules are not averaged, even where no override labels them (a bundle's own)
    other = copy.deepcopy(draw1)
    for row in other["per_task"]:
        row["adaptation"] = {**row["adaptation"], "steps": row["adaptation"]["steps"] * 10}
    assert "mean over demo draws" not in tables([seed0, other])
    # --means-only: the mean row stands for both draws' rows
    full = tables([seed0, draw1], with_paper=False).splitlines()
    assert len(full) == 5 and tables([seed0, draw1], means_only=True, with_paper=False).splitlines() == [
        *full[:2], next(line for line in full if "mean over demo draws" in line)]  # fmt: skip


def test_runs_table_of_the_committed_results() -> None:
    from pathlib import Path

    from dmil_deploy.eval.report import load_results, runs_table

    out = runs_table(load_results([str(Path(__file__).parent.parent / "docs" / "results")]))
    assert "| ml10-dmil.json | DMIL | ML10 | 3000 |" in out and "| ml45-dmil.json | DMIL | ML45 | 5000 |" in out


def test_difference_from_a_baseline() -> None:
    """`dmil report --versus bc`: each cell is the difference of the two means, with sqrt(se_a^2 + se_b^2)."""
    from pathlib import Path

    from dmil_deploy.eval.report import difference_table, load_results

    root = Path(__file__).parent.parent / "docs" / "results"
    dmil, bc = load_results([str(root / "ml10-dmil.json"), str(root / "ml10-bc.json")])

    def stats(result: dict, k: int) -> tuple[float, float]:  # meta-train, from the per-task rows directly
        rows = [r for r in result["per_task"] if r["task"] in result["splits"]["train"] and r["k"] == k]
        eps = [float(e["success"]) for r in rows for e in r["episodes"]]
        return sum(r["success"] for r in rows) / len(rows), float(np.std(eps) / np.sqrt(len(eps)))

    (m1, s1), (b1, t1) = stats(dmil, 1), stats(bc, 1)
    out = difference_table([dmil, bc], "bc")
    assert f"| ML10 meta-train | DMIL | {m1 - b1:+.3f}±{np.hypot(s1, t1):.3f} |" in out
    assert "| ML10 meta-test | DMIL |" in out
    with pytest.raises(ValueError, match="no suite has exactly one plain MAML-BC"):
        difference_table([dmil, bc], "maml-bc")


def test_report_keeps_two_runs_with_one_label_apart() -> None:
    """Two results of one suite with the same label (one method in two layouts) get a row and a column each,
    named by their files, rather than one replacing the other."""
    import copy
    from pathlib import Path

    from dmil_deploy.eval.report import load_results, per_task_table, tables

    first = load_results([str(Path(__file__).parent.parent / "docs" / "results" / "ml10-dmil.json")])[0]
    second = copy.deepcopy(first) | {"file": "ml10-dmil-other.json"}
    for row in second["per_task"]:
        row["success"] = 1.0
    out = tables([first, second], with_paper=False)
    assert "| DMIL [ml10-dmil.json] |" in out and "| DMIL [ml10-dmil-other.json] | 1.000" in out
    assert "DMIL [ml10-dmil.json] | DMIL [ml10-dmil-other.json]" in per_task_table([first, second], "ML10")
    assert "| DMIL |" in tables([first], with_paper=False)  # a label alone keeps its plain name


def test_a_task_outside_the_chosen_splits_is_refused(suite) -> None:
    from dmil_deploy.eval.fewshot import few_shot_plan

    root, _ = suite
    _, _, tasks, _ = few_shot_plan(root, ["train", "test"], [1])
    with pytest.raises(ValueError, match=r"--tasks \['no-such-task-v3'\]: not in the splits"):
        few_shot_plan(root, ["train", "test"], [1], only=["no-such-task-v3"])
    assert few_shot_plan(root, ["train", "test"], [1], only=[tasks[-1][1]])[2] == [tasks[-1]]
