"""The `dmil` command: collect demonstrations, meta-train, export a bundle, evaluate, report, plot, inspect, and the
synthetic demonstration. Options come from the configs' dataclasses (`cli_args`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dmil_deploy.algo.config import PRESETS, VARIANTS, TrainConfig, make_config
from dmil_deploy.cli_args import add_options, build, given, list_argument
from dmil_deploy.data import importers
from dmil_deploy.envs.collect import CollectConfig
from dmil_deploy.envs.registry import SIMULATORS
from dmil_deploy.eval.fewshot import EvalConfig
from dmil_deploy.eval.heldout import HeldoutConfig


def add_few_shot_args(parser: argparse.ArgumentParser, cls: type, out_example: str) -> None:
    """A checkpoint, the collected suite whose few-shot demos it adapts on, the result file, then `cls`'s flags."""
    parser.add_argument(
        "checkpoint", help="checkpoint directory, or a bundle directory (its spec's adaptation defaults apply)"
    )
    parser.add_argument("--data", required=True, help="the collected suite (its fewshot/ split and manifest)")
    parser.add_argument("--out", required=True, help=f"result JSON to write (e.g. {out_example})")
    add_options(parser, cls)


def config_from_args(args: argparse.Namespace, preset: str) -> TrainConfig:
    """The preset, with the flags given on top (a flag that contradicts the variant raises)."""
    return make_config(preset, **given(TrainConfig, args))


def _presets_epilog() -> str:
    lines = ["presets (applied first; explicit flags override them):"]
    lines += [f"  {name}: {json.dumps(values)}" for name, values in PRESETS.items()]
    lines.append("variants: " + ", ".join(VARIANTS))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dmil",
        description="Dual Meta Imitation Learning: meta-train a two-level policy on demonstrations, adapt it "
        "to a new task from one demonstration, and deploy it.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    train = sub.add_parser(
        "train",
        help="meta-train a hierarchy and write a checkpoint (resumes if OUT holds one)",
        description="Meta-train a DMIL hierarchy (or a baseline variant) and write a resumable checkpoint.",
        epilog=_presets_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = train.add_mutually_exclusive_group()
    source.add_argument("--data", help="a demonstration directory in the documented format (docs/data-format.md)")
    source.add_argument(
        "--suite", default="synthetic", choices=["synthetic"], help="built-in data (default: synthetic)"
    )
    list_argument(
        train,
        "--tasks",
        commas=False,
        help="--data: the tasks to train on, separated by spaces (default: the manifest's train split)",
    )
    train.add_argument(
        "--split-of",
        default=None,
        metavar="SUITE",
        help="--data: train on this suite's train split, a subset of the collected tasks (e.g. Kitchen-TopBurner "
        "on data collected as Kitchen)",
    )
    train.add_argument(
        "--embodiment",
        default=None,
        metavar="FILE_OR_KEY",
        help="--data: the robot the data was recorded on: an embodiment file (docs/embodiments.md; a path relative to "
        "where the command runs, as the shell reads it) or a built-in embodiment's key (default: the manifest's "
        "'embodiment', a key or a file path relative to the data directory)",
    )
    train.add_argument("--demos-per-task", type=int, default=30, help="synthetic suite: demos per task (default: 30)")
    train.add_argument("--out", required=True, help="checkpoint directory (an existing checkpoint is resumed)")
    train.add_argument(
        "--preset", default=None, choices=sorted(PRESETS), help="defaults: synthetic for the synthetic suite"
    )
    add_options(train, TrainConfig)

    collect = sub.add_parser(
        "collect",
        help="record scripted-expert demonstrations (parallel, resumable)",
        description="Record success-filtered scripted-expert demonstrations in the documented on-disk format "
        "(docs/data-format.md). An interrupted run continues where it stopped.",
    )
    collect.add_argument("env", choices=list(SIMULATORS), help="simulator")
    add_options(collect, CollectConfig, skip=("env",))
    importers.add_parser(sub)  # dmil import {lerobot,robomimic}

    export = sub.add_parser(
        "export",
        help="export a checkpoint as a bundle (spec.json + weights.safetensors + hierarchy.onnx)",
        description="Export a checkpoint's meta-trained hierarchy as a bundle that the server (or onnxruntime "
        "alone) can load. Given a bundle instead, write it again with this version (same weights; a bundle from "
        "before observation limits gains them, and its ONNX graph the observation clamp).",
    )
    export.add_argument("checkpoint", help="checkpoint directory (or a bundle directory to re-export)")
    export.add_argument("--out", required=True, help="bundle directory to create (must not exist or be empty)")
    export.add_argument("--name", default=None, help="model name in the spec (default: the --out directory's name)")
    export.add_argument(
        "--embodiment",
        default=None,
        metavar="FILE_OR_KEY",
        help="an embodiment file (docs/embodiments.md) or a built-in key (default: the one the training data "
        "recorded, else its simulator's). Re-exporting a bundle with a file of its embodiment recomputes the "
        "observation limits with the file's least margins (how a slot's limits are widened)",
    )
    export.add_argument(
        "--adapt-steps", type=int, default=None, help="re-exporting a bundle: its new default test-time steps"
    )
    export.add_argument("--adapt-lr", type=float, default=None, help="re-exporting a bundle: its new default lr")
    export.add_argument(
        "--adapt-window",
        type=int,
        default=None,
        help="re-exporting a bundle: adapt on windows of this many steps by default (settings.window)",
    )
    export.add_argument(
        "--schedule-chosen-on",
        default=None,
        metavar="TEXT",
        help="with --adapt-steps/--adapt-lr/--adapt-window: how they were chosen (recorded in the spec's provenance)",
    )
    list_argument(export, "--gripper-channels", kind=int, help="generic robots: the gripper action channels (e.g. 6)")
    export.add_argument(
        "--retrieval-index",
        action="store_true",
        help="also write retrieval.safetensors: segments of the training tasks' demonstrations that adaptation's "
        "settings.retrieve draws the nearest of (docs/bundle.md#retrieval; from a checkpoint or a bundle; not for "
        "--future-horizon runs)",
    )
    export.add_argument(
        "--retrieval-data",
        default=None,
        help="with --retrieval-index: the data directory (default: the one the checkpoint trained on)",
    )
    export.add_argument(
        "--retrieval-segments",
        type=int,
        default=None,
        help="with --retrieval-index: the most segments kept, drawn at random (default 10000: 17 MB for a Sawyer)",
    )

    evaluate = sub.add_parser(
        "evaluate",
        help="few-shot evaluation of a checkpoint: adapt on k demos per task, roll out, report success",
        description="The paper's protocol: for each task and k, adapt on k few-shot demonstrations and roll out "
        "fresh evaluation episodes; writes a JSON result and prints a summary.",
    )
    add_few_shot_args(evaluate, EvalConfig, "docs/results/ml10-dmil.json")

    held = sub.add_parser(
        "heldout",
        help="held-out imitation error of adapted policies (a low-variance companion to success rates)",
        description="For each task and k: adapt on k few-shot demos (several draws), then measure the action MSE "
        "(normalised units) on the task's other few-shot demos. Writes JSON and prints a table.",
    )
    add_few_shot_args(held, HeldoutConfig, "docs/results/heldout/ml10-dmil.json")

    report = sub.add_parser("report", help="result JSON files -> the paper's Table 1 layout (Markdown)")
    report.add_argument("results", nargs="+", help="result JSON files or directories of them")
    report.add_argument("--within-300", action="store_true", help="success within 300 steps instead of 500")
    report.add_argument(
        "--measure",
        default=None,
        metavar="NAME",
        help="an episode measure recorded beside success, instead of it (Kitchen: completed_in_order, "
        "completed_any_order: sub-tasks completed per episode; best5_completed_in_order and best5_completed_any_order: "
        "the mean of each task's best 5 episodes, as the authors' Kitchen evaluation kept them)",
    )
    report.add_argument(
        "--schedule", action="store_true", help="label every row with its test-time schedule (no paper rows)"
    )
    report.add_argument("--no-paper", action="store_true", help="leave out the paper's rows")
    report.add_argument(
        "--means-only",
        action="store_true",
        help="a method evaluated at several demonstration draws or training seeds: only its mean row",
    )
    report.add_argument("--runs", action="store_true", help="list each result's training steps, wall times, code")
    report.add_argument("--per-task", default=None, metavar="SUITE", help="a per-task table of one suite instead")
    report.add_argument(
        "--versus",
        default=None,
        metavar="VARIANT",
        help="a table of each method's difference from VARIANT's run on the same suite (e.g. bc), cell by cell, "
        "with the standard error of the difference, instead",
    )
    report.add_argument(
        "--episodes", type=int, default=None, help="use the first N evaluation episodes of each task (default: all)"
    )

    plot = sub.add_parser("plot", help="PNG pictures: training curves, skill probabilities before/after adaptation")
    plot.add_argument("--curves", nargs="*", default=[], help="run directories (their train_log.csv)")
    plot.add_argument("--skills", default=None, help="a checkpoint: plot p(z|s) along few-shot demos")
    plot.add_argument("--data", default=None, help="--skills: the collected suite")
    list_argument(
        plot, "--tasks", commas=False, help="--skills: the tasks, separated by spaces (default: the test split)"
    )
    plot.add_argument(
        "--episode", default=None, metavar="FILE", help="a recorded episode (.mcap, from dmil-server's recorder): "
        "its sub-skill strip, observation and action traces, outcome",
    )  # fmt: skip
    plot.add_argument("--task", default=None, help="--episode: the task, to mark its stages where the simulator can")
    plot.add_argument("--out", required=True, help="PNG to write")

    info = sub.add_parser("info", help="print a checkpoint's configuration and provenance")
    info.add_argument("checkpoint", help="checkpoint directory")

    demo = sub.add_parser(
        "demo",
        help="the synthetic demonstration: meta-train DMIL and two baselines, adapt from one demo, compare",
        description="Meta-trains DMIL, multi-task EM and multi-task BC on the synthetic point-mass family, adapts "
        "each from ONE demonstration of held-out tasks, and prints query-set BC loss and segmentation agreement.",
    )
    demo.add_argument("--steps", type=int, default=None, help="meta-steps (default: the synthetic preset's)")
    demo.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    return parser


def cmd_train(args: argparse.Namespace) -> int:
    """One process, or each rank of a torchrun launch (the trainer reads torchrun's environment)."""
    from dmil_deploy.train.distributed import leave
    from dmil_deploy.train.trainer import Trainer

    if args.data:
        from dmil_deploy.train.from_data import trainer_from_data

        cfg = config_from_args(args, args.preset or "cpu")
        if args.tasks and args.split_of:
            raise SystemExit("dmil train: give --tasks or --split-of, not both")
        trainer = trainer_from_data(cfg, args.data, args.out, args.tasks, args.split_of, args.embodiment)
    else:
        from dmil_deploy.envs import synthetic

        cfg = config_from_args(args, args.preset or "synthetic")
        tasks = synthetic.make_dataset(synthetic.train_tasks(), args.demos_per_task, seed=cfg.seed)
        trainer = Trainer(cfg, tasks, out_dir=args.out, extra={"suite": args.suite})
    say = print if trainer.world.is_main else lambda *_: None
    if trainer.step:
        say(f"resuming {args.out} at step {trainer.step}/{cfg.steps}")
    trainer.train()
    say(f"wrote {args.out} (step {trainer.step}); log: {args.out}/train_log.csv")
    leave()
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from dmil_deploy.envs.collect import collect

    cfg = build(CollectConfig, args, env=args.env)
    manifest = collect(cfg)
    rates = {t: round(v["expert_success_rate"], 3) for t, v in manifest["tasks"].items()}
    print(f"wrote {cfg.out}: {len(rates)} tasks; expert success rates: {rates}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from dmil_deploy.deploy.bundle import load_bundle, reexport_bundle
    from dmil_deploy.train.export import export_checkpoint

    grippers = tuple(args.gripper_channels or ())
    given_schedule = any(v is not None for v in (args.adapt_steps, args.adapt_lr, args.adapt_window))
    if (Path(args.checkpoint) / "spec.json").is_file():
        from dmil_deploy.embodiments import resolve_embodiment

        emb = resolve_embodiment(args.embodiment) if args.embodiment else None
        schedule = {"steps": args.adapt_steps, "lr": args.adapt_lr, "window": args.adapt_window,
                    "chosen_on": args.schedule_chosen_on} if given_schedule else None  # fmt: skip
        out = reexport_bundle(args.checkpoint, args.out, args.name, emb, schedule, retrieval_options(args))
    elif given_schedule:
        raise ValueError(
            "--adapt-steps/--adapt-lr/--adapt-window re-export a bundle; a checkpoint exports its training config's"
        )
    else:
        retrieval = retrieval_options(args)
        out = export_checkpoint(args.checkpoint, args.out, args.name, args.embodiment, grippers, retrieval)
    bundle = load_bundle(out)
    print(
        f"wrote bundle {out} (model {bundle.name!r}, {bundle.spec['embodiment']}, obs {bundle.obs_dim}, "
        f"act {bundle.act_dim}, K={bundle.spec['num_skills']})"
    )
    return 0


def retrieval_options(args: argparse.Namespace):
    """`dmil export`'s --retrieval-* options (None: no index asked for); the others refused without the first."""
    from dmil_deploy.deploy.retrieval import RetrievalOptions

    if not args.retrieval_index:
        if args.retrieval_data is not None or args.retrieval_segments is not None:
            raise ValueError("--retrieval-data and --retrieval-segments need --retrieval-index")
        return None
    if args.retrieval_segments is None:
        return RetrievalOptions(args.retrieval_data)
    return RetrievalOptions(args.retrieval_data, args.retrieval_segments)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from dmil_deploy.eval.fewshot import evaluate, write_results

    result = evaluate(args.checkpoint, args.data, build(EvalConfig, args))
    path = write_results(result, args.out)
    for key, row in result["summary"].items():
        within = f"within 300 steps {row['success_300']:.3f}"
        print(f"{key:<16} success {row['success']:.3f}  ({within}, {row['tasks']} tasks)")
    print(f"wrote {path}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from dmil_deploy.eval.report import (
        difference_table,
        first_episodes,
        load_results,
        per_task_table,
        runs_table,
        tables,
    )

    key = args.measure or ("success_300" if args.within_300 else "success")
    results = [first_episodes(r, args.episodes) for r in load_results(args.results)]
    if args.runs:
        print(runs_table(results))
    elif args.per_task:
        print(per_task_table(results, args.per_task, key))
    elif args.versus:
        print(difference_table(results, args.versus, key))
    else:
        print(tables(results, key, schedule=args.schedule, with_paper=not args.no_paper, means_only=args.means_only))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from dmil_deploy.eval import plots

    if args.skills:
        from dmil_deploy.data.format import read_manifest

        tasks = args.tasks or read_manifest(args.data).get("split", {}).get("test")
        if not tasks:
            raise ValueError(f"--skills: {args.data}'s manifest lists no test tasks; name the tasks with --tasks")
        path = plots.plot_skill_probabilities(args.skills, args.data, tasks, args.out)
    elif args.episode:
        path = plots.plot_episode(args.episode, args.out, args.task)
    elif args.curves:
        path = plots.plot_training_curves(args.curves, args.out)
    else:
        raise ValueError("give --curves RUN [RUN ...], --skills CHECKPOINT --data DIR or --episode FILE")
    print(f"wrote {path}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from dmil_deploy.train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(args.checkpoint)
    summary = {
        "step": ckpt.step,
        "obs_dim": ckpt.obs_dim,
        "act_dim": ckpt.act_dim,
        "control_rate_hz": ckpt.control_rate_hz,
        "tasks": ckpt.tasks,
        "config": ckpt.config.to_dict(),
        "provenance": {k: v for k, v in ckpt.extra.items() if k != "sampler_state"},
    }
    print(json.dumps(summary, indent=1))
    return 0


def cmd_heldout(args: argparse.Namespace) -> int:
    from dmil_deploy.eval.heldout import heldout

    result = heldout(args.checkpoint, args.data, build(HeldoutConfig, args))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    for key, mse in result["summary"].items():
        print(f"{key:<16} held-out action MSE {mse:.4f}")
    print(f"wrote {out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from dmil_deploy.eval.synthetic import run_demo

    run_demo(steps=args.steps, seed=args.seed)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return {
            "train": cmd_train,
            "collect": cmd_collect,
            "import": importers.run,
            "export": cmd_export,
            "evaluate": cmd_evaluate,
            "heldout": cmd_heldout,
            "report": cmd_report,
            "plot": cmd_plot,
            "info": cmd_info,
            "demo": cmd_demo,
        }[args.command](args)
    except (ValueError, FileNotFoundError) as err:  # BundleError and InputError are ValueErrors
        print(f"dmil {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
