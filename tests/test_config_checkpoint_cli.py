"""Config round trip, the checkpoint format, resuming, and the `dmil` command."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from dmil_deploy.algo.config import PRESETS, TrainConfig, make_config
from dmil_deploy.algo.dmil import LevelParams, hierarchy_actions
from dmil_deploy.cli import build_parser, config_from_args
from dmil_deploy.cli_args import add_options, build
from dmil_deploy.data.demos import Demo, demos_to_batch
from dmil_deploy.envs import synthetic
from dmil_deploy.eval.fewshot import EvalConfig
from dmil_deploy.settings import AdaptSettings, InputError
from dmil_deploy.train.checkpoint import load_checkpoint
from dmil_deploy.train.trainer import Trainer


def test_config_round_trip() -> None:
    for preset in PRESETS:
        cfg = make_config(preset, variant="dmil-low", continuity=0.0, em="soft")
        again = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert again == cfg
    assert make_config("paper").hidden_sizes == (512, 512, 512)
    with pytest.raises(ValueError, match="unknown config keys"):
        TrainConfig.from_dict({"hiden": 3})


def test_cli_flags_override_preset() -> None:
    args = build_parser().parse_args(
        ["train", "--out", "x", "--preset", "paper", "--inner-steps", "2", "--first-order", "--adapt-lr", "0.5"]
    )
    cfg = config_from_args(args, args.preset)
    assert (cfg.hidden, cfg.inner_steps, cfg.first_order, cfg.adapt.lr) == (512, 2, True, 0.5)
    assert cfg.adapt.steps == TrainConfig().adapt.steps


def test_cli_help_shows_defaults() -> None:
    out = subprocess.run([sys.executable, "-m", "dmil_deploy.cli", "train", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    text = " ".join(out.stdout.split())  # argparse wraps lines
    for expected in ("--inner-lr", "(default: 0.0005)", "--continuity", "(default: 0.1)", "--first-order", "paper:"):
        assert expected in text
    top = subprocess.run([sys.executable, "-m", "dmil_deploy.cli", "--help"], capture_output=True, text=True)
    assert top.returncode == 0 and "train" in top.stdout and "demo" in top.stdout


def quick_cfg(**kw) -> TrainConfig:
    return synthetic.synthetic_config(hidden=16, depth=1, tasks_per_step=2, inner_steps=1, log_every=2, **kw)


@pytest.fixture(scope="module")
def tasks():
    return synthetic.make_dataset(synthetic.train_tasks()[:4], 5, seed=0)


def test_checkpoint_round_trip_gives_identical_actions(tmp_path, tasks) -> None:
    trainer = Trainer(quick_cfg(steps=4), tasks, out_dir=tmp_path, control_rate_hz=12.5, progress=False)
    model = trainer.train()
    ckpt = load_checkpoint(tmp_path)
    assert (ckpt.step, ckpt.control_rate_hz, ckpt.obs_dim, ckpt.act_dim) == (4, 12.5, 2, 2)
    assert ckpt.config == trainer.cfg and ckpt.tasks == sorted(tasks)
    loaded = ckpt.build_model()
    obs = demos_to_batch(next(iter(tasks.values())), ckpt.normalizer).flat_obs
    a1, z1 = hierarchy_actions(model, LevelParams(*model.split_params()), obs)
    a2, z2 = hierarchy_actions(loaded, LevelParams(*loaded.split_params()), obs)
    assert torch.equal(a1, a2) and torch.equal(z1, z2)
    rows = (tmp_path / "train_log.csv").read_text().splitlines()
    assert rows[0].startswith("step,ho_loss,lo_loss,switch_rate,skill_usage") and len(rows) == 3


def test_resume_continues_exactly(tmp_path, tasks) -> None:
    """Stopping after 3 steps and resuming to 6 gives the same weights as 6 steps in one go."""
    Trainer(quick_cfg(steps=6), tasks, out_dir=tmp_path / "a", progress=False).train()
    Trainer(quick_cfg(steps=6), tasks, out_dir=tmp_path / "b", progress=False).train(steps=3)
    with (tmp_path / "b" / "train_log.csv").open("a") as f:  # a row logged after the checkpoint, then a crash
        f.write("5,9,9,9,1 0 0,9\n")
    resumed = Trainer(quick_cfg(steps=6), tasks, out_dir=tmp_path / "b", progress=False)
    assert resumed.step == 3
    resumed.train()
    a, b = load_checkpoint(tmp_path / "a").state_dict, load_checkpoint(tmp_path / "b").state_dict
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)

    def steps(run: str) -> list[int]:
        return [int(r["step"]) for r in csv.DictReader((tmp_path / run / "train_log.csv").open())]

    assert steps("a") == [2, 4, 6] and steps("b") == [2, 3, 4, 6]  # no row twice after resuming


def test_resume_refuses_other_data(tmp_path, tasks) -> None:
    """A checkpoint resumed on data of another observation size (another layout) is refused, naming both."""
    Trainer(quick_cfg(steps=1), tasks, out_dir=tmp_path, progress=False).train()
    wider = {
        name: [Demo(np.pad(d.observations, ((0, 0), (0, 3))), d.actions, d.info) for d in demos]
        for name, demos in tasks.items()
    }
    obs_dim = next(iter(tasks.values()))[0].observations.shape[1]
    with pytest.raises(ValueError, match=rf"trained on {obs_dim}-d observations .* the data has {obs_dim + 3}-d"):
        Trainer(quick_cfg(steps=2), wider, out_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match=r"\(panda-robosuite/2\), but the data .* \(panda-robosuite/3\)"):
        meta = json.loads((tmp_path / "checkpoint.json").read_text())
        meta["extra"]["embodiment"] = "panda-robosuite/2"
        (tmp_path / "checkpoint.json").write_text(json.dumps(meta))
        Trainer(quick_cfg(steps=2), tasks, out_dir=tmp_path, extra={"embodiment": "panda-robosuite/3"}, progress=False)


def test_checkpoint_refusals(tmp_path, tasks) -> None:
    with pytest.raises(FileNotFoundError, match=r"checkpoint\.json is missing"):
        load_checkpoint(tmp_path)
    Trainer(quick_cfg(steps=1), tasks, out_dir=tmp_path, progress=False).train()
    meta = json.loads((tmp_path / "checkpoint.json").read_text())
    meta["config"]["hidden"] = 32
    (tmp_path / "checkpoint.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="do not match the architecture"):
        load_checkpoint(tmp_path)
    meta["format"] = "dmil-checkpoint/99"
    (tmp_path / "checkpoint.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unknown checkpoint format"):
        load_checkpoint(tmp_path)


def test_cli_train_and_info(tmp_path) -> None:
    out = tmp_path / "ckpt"
    cmd = [
        sys.executable,
        "-m",
        "dmil_deploy.cli",
        "train",
        "--out",
        str(out),
        "--steps",
        "3",
        "--hidden",
        "8",
        "--depth",
        "1",
        "--demos-per-task",
        "3",
        "--tasks-per-step",
        "2",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    info = subprocess.run([sys.executable, "-m", "dmil_deploy.cli", "info", str(out)], capture_output=True, text=True)
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["step"] == 3 and summary["config"]["hidden"] == 8 and summary["provenance"]["suite"] == "synthetic"
    bad = subprocess.run(
        [sys.executable, "-m", "dmil_deploy.cli", "info", str(tmp_path)], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "is missing" in bad.stderr


def test_list_options_take_spaces_and_still_split_commas_with_a_warning() -> None:
    parse = build_parser().parse_args
    spaced = parse(["evaluate", "ckpt", "--data", "d", "--out", "o", "--shots", "1", "3", "--splits", "test"])
    assert build(EvalConfig, spaced).shots == [1, 3] and build(EvalConfig, spaced).splits == ["test"]
    with pytest.warns(FutureWarning, match="comma-separated values are deprecated"):
        commas = parse(["evaluate", "ckpt", "--data", "d", "--out", "o", "--shots", "1,3"])
    assert build(EvalConfig, commas).shots == [1, 3]
    assert build(EvalConfig, parse(["evaluate", "ckpt", "--data", "d", "--out", "o"])) == EvalConfig()
    with pytest.raises(SystemExit):  # a value of the wrong type is refused by argparse, naming the flag
        parse(["evaluate", "ckpt", "--data", "d", "--out", "o", "--shots", "one"])


def test_a_list_options_help_says_its_variable_takes_commas() -> None:
    """The flag takes values separated by spaces, its environment variable (one string) by commas: the help says so."""
    from server.cli import ServerOptions

    parser = __import__("argparse").ArgumentParser()
    add_options(parser, ServerOptions)
    text = " ".join(parser.format_help().split())
    assert "(env DMIL_BUNDLES, comma-separated)" in text and "(env DMIL_PORT)" in text


def test_task_lists_keep_the_commas_of_kitchen_task_names() -> None:
    kitchen = ["microwave,kettle,top-burner,light-switch", "kettle,microwave"]
    args = build_parser().parse_args(["train", "--data", "d", "--out", "o", "--tasks", *kitchen])
    assert args.tasks == kitchen
    args = build_parser().parse_args(["plot", "--skills", "c", "--out", "o", "--tasks", kitchen[0], "--tasks", "x"])
    assert args.tasks == [kitchen[0], "x"]


def test_adaptation_flags_are_one_settings_shape() -> None:
    args = build_parser().parse_args(["evaluate", "ckpt", "--data", "d", "--out", "o", "--adapt-steps", "5"])
    assert build(EvalConfig, args).adapt == AdaptSettings(steps=5)
    args = build_parser().parse_args(["evaluate", "c", "--data", "d", "--out", "o", "--adapt-levels", "low"])
    assert build(EvalConfig, args).adapt.levels == "low"
    with pytest.raises(InputError, match="steps must be an integer"):  # the one validation, wherever they come from
        EvalConfig(adapt={"steps": -1})
    with pytest.raises(InputError, match="unknown adaptation settings"):
        EvalConfig(adapt={"stpes": 5})
