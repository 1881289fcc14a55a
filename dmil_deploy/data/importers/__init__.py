"""`dmil import`: a user's LeRobot or robomimic dataset into the `dmil-demos/1` layout (docs/data-format.md) that
`dmil train --data` reads. `lerobot.py` and `robomimic.py` read the two formats, `common.py` writes the layout.
Importing this package loads neither pyarrow nor h5py; each format loads its library when it runs."""

from __future__ import annotations

import argparse

from dmil_deploy.cli_args import list_argument

DESCRIPTION = """Import demonstrations recorded in another format into the layout `dmil train --data` reads:
OUT/train/<task>.npz (observations, actions, episode_ends), OUT/fewshot/<task>.npz (with --fewshot-per-task) and
OUT/manifest.json (the source, obs_dim, act_dim, the observation slots (key, dim) in order, act_low/act_high: each
action channel's min and max over the data, control_rate_hz, the train split, each task's episodes and steps)."""

LEROBOT = """A LeRobotDataset directory (codebase v2.0, v2.1 or v3.0) on disk; nothing is downloaded and no video or
image column is read. Every parquet file under DIR/data is read; rows are grouped into episodes by episode_index and
ordered by frame_index. observation = the observation.state column (or the --state-keys columns concatenated in the
given order), action = the action column (--action-key); an episode's task = its rows' task_index through
meta/tasks.jsonl (v2.x) or meta/tasks.parquet (v3.0); each task string becomes a file name (lower-cased, other
characters than a-z 0-9 . _ - replaced by '-'; the manifest keeps the string). control_rate_hz = meta/info.json's
fps. Needs pyarrow (pip install 'dmil-deploy[import]')."""

ROBOMIMIC = """robomimic HDF5 files, one task each (named --task when there is one file, else each file's stem).
observation = the --obs-keys datasets data/<demo>/obs/<key>, each flattened per step, concatenated in the given
order; action =
data/<demo>/actions; demos in numeric order (demo_2 before demo_10), or only those of mask/<--filter>.
control_rate_hz = env_kwargs.control_freq of data.attrs['env_args'], else --control-rate-hz. states, rewards and
dones are not read."""

FEWSHOT_HELP = (
    "keep each task's last N episodes apart in fewshot/<task>.npz (default 0: all train; a robot adapts on a "
    "demonstration it records at deployment, and without a simulator `dmil evaluate` cannot use them; give N > k "
    "to measure `dmil heldout` at k shots)"
)


def add_parser(sub) -> None:
    """`dmil import {lerobot,robomimic}` on the `dmil` command's subparsers."""
    parser = sub.add_parser(
        "import",
        help="import a LeRobot dataset or a robomimic file as demonstrations to train on",
        description=DESCRIPTION,
    )
    kinds = parser.add_subparsers(dest="source", required=True, metavar="FORMAT")
    lerobot = kinds.add_parser("lerobot", help="a LeRobotDataset directory (v2.0, v2.1, v3.0)", description=LEROBOT)
    lerobot.add_argument("dir", metavar="DIR", help="the dataset's root (holding meta/info.json and data/)")
    list_argument(
        lerobot,
        "--state-keys",
        commas=False,
        metavar="KEY",
        help="the columns that make the observation, in order (default: observation.state)",
    )
    lerobot.add_argument("--action-key", default="action", help="the action column (default: action)")
    robomimic = kinds.add_parser("robomimic", help="robomimic HDF5 files (one task each)", description=ROBOMIMIC)
    robomimic.add_argument("file", metavar="FILE", nargs="+", help="the .hdf5 file(s): one task each")
    list_argument(
        robomimic,
        "--obs-keys",
        commas=False,
        required=True,
        metavar="KEY",
        help="the data/<demo>/obs/<key> datasets that make the observation, in order",
    )
    robomimic.add_argument("--task", default=None, help="one file: the task's name (default: each file's stem)")
    robomimic.add_argument("--filter", default=None, metavar="NAME", help="only the demos listed in mask/NAME")
    for p, rate in ((lerobot, "default: meta/info.json's fps"), (robomimic, "needed when env_args has none")):
        p.add_argument("--out", required=True, help="the directory to write (must be missing or empty)")
        p.add_argument("--fewshot-per-task", type=int, default=0, metavar="N", help=FEWSHOT_HELP)
        p.add_argument("--control-rate-hz", type=float, default=None, help=f"the recording's control rate ({rate})")
        p.add_argument(
            "--embodiment",
            default=None,
            metavar="FILE_OR_KEY",
            help="recorded in the manifest for `dmil train`: the robot's embodiment file (a path, relative to where "
            "the command runs) or a built-in embodiment's key NAME/VERSION (default: none). A file that declares "
            "its action kinds gives them (and its channels' physical limits, the action bounds)",
        )
        add_action_options(p)
        p.add_argument("--force", action="store_true", help="replace the data of a non-empty OUT")


ACTION_KINDS_HELP = (
    "what each action channel commands: velocity, delta (both held by zero when no fresh action arrives), "
    "absolute (a joint target: held at the last target applied, before any at the joint's reading) or gripper "
    "(held at its last command); one kind for every channel, or one per channel, separated by spaces. Needed when "
    "neither the embodiment file nor the dataset's channel names (LeRobot's *.pos, *.vel) say: there is no default"
)
READINGS_HELP = (
    "one observation dimension (an index, separated by spaces) per absolute channel, in channel order: the one "
    "that reads that channel's joint, where a robot holds before its first action (default: LeRobot's "
    "observation column of the same name)"
)
HELDOUT_HELP = (
    "tasks (names or file names, separated by spaces) kept out of training: every episode goes to "
    "fewshot/<task>.npz and the task to the test split, so `dmil heldout --splits test` measures tasks the model "
    "never saw"
)


def add_action_options(parser) -> None:
    list_argument(parser, "--action-kinds", commas=False, metavar="KIND", help=ACTION_KINDS_HELP)
    list_argument(parser, "--action-readings", kind=int, commas=False, metavar="DIM", help=READINGS_HELP)
    list_argument(parser, "--heldout", commas=False, metavar="TASK", help=HELDOUT_HELP)


def run(args: argparse.Namespace) -> int:
    from dmil_deploy.data.importers.common import ImportChoices, recorded_embodiment

    common = {
        "fewshot_per_task": args.fewshot_per_task,
        "control_rate_hz": args.control_rate_hz,
        "embodiment": recorded_embodiment(args.embodiment),
        "force": args.force,
        "choices": ImportChoices(args.action_kinds, args.action_readings, args.heldout),
    }
    if args.source == "lerobot":
        from dmil_deploy.data.importers.lerobot import import_lerobot

        manifest = import_lerobot(args.dir, args.out, args.state_keys, args.action_key, **common)
    else:
        from dmil_deploy.data.importers.robomimic import import_robomimic

        manifest = import_robomimic(args.file, args.out, args.obs_keys, args.task, filter_key=args.filter, **common)
    tasks = manifest["tasks"]
    episodes = sum(t["episodes"] + t["fewshot_episodes"] for t in tasks.values())
    print(
        f"wrote {args.out}: {len(tasks)} task(s), {episodes} episodes, obs_dim {manifest['obs_dim']}, act_dim "
        f"{manifest['act_dim']}, {manifest['control_rate_hz']:g} Hz; train with `dmil train --data {args.out} ...`"
    )
    return 0
