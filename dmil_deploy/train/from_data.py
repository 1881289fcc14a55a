"""`dmil train --data DIR`: a trainer on a collected or imported dataset, with what the checkpoint records of it (the
embodiment, or the action kinds the import recorded) and the action bounds it serves within."""

from __future__ import annotations

from pathlib import Path

from dmil_deploy.algo.config import TrainConfig


def trainer_from_data(
    cfg: TrainConfig, data: str | Path, out: str | Path, tasks: list[str] | None, split_of: str | None,
    embodiment: str | None,
):  # fmt: skip
    """The trainer of `cfg` on the data's train split (or `tasks`, or the suite `split_of`'s train split)."""
    from dmil_deploy.data.format import load_split, read_manifest
    from dmil_deploy.envs.registry import task_split
    from dmil_deploy.train.trainer import Trainer

    manifest = read_manifest(data)
    names = tasks or task_split(manifest, split_of).get("train")
    demos = load_split(data, "train", names)
    suite = split_of or manifest.get("suite", "custom")
    extra = {"data": str(data), "suite": suite, "env": manifest.get("env")}
    extra |= embodiment_record(embodiment, manifest, str(data))
    return Trainer(
        cfg,
        demos,
        out_dir=out,
        act_bounds=training_bounds(manifest, extra),
        control_rate_hz=manifest.get("control_rate_hz", 10.0),
        extra=extra,
    )


def embodiment_record(given: str | None, manifest: dict, data: str) -> dict:
    """What a checkpoint records of the robot its data was recorded on: the embodiment's key and its definition
    (so that exporting needs no file), else the action kinds the import recorded. `given` (--embodiment) is a path
    relative to where the command runs, the manifest's own `embodiment` one relative to the data."""
    from dmil_deploy.embodiments import resolve_embodiment

    ref, base = (given, None) if given else (manifest.get("embodiment"), data)
    kinds = {"action_kinds": manifest.get("action_kinds"), "action_readings": manifest.get("action_readings")}
    if not ref:
        return {"embodiment": None, **(kinds if kinds["action_kinds"] else {})}
    emb = resolve_embodiment(ref, base=base)
    if kinds["action_kinds"] and list(emb.action_kinds) != list(kinds["action_kinds"]):
        raise SystemExit(
            f"dmil train: the data's action kinds {kinds['action_kinds']} (its manifest, as imported) disagree with "
            f"{emb.key}'s {list(emb.action_kinds)}: declare the kinds in the embodiment file (docs/embodiments.md)"
        )
    return {"embodiment": emb.key, "embodiment_definition": emb.to_file_dict()}


def training_bounds(manifest: dict, record: dict) -> tuple[list[float], list[float]] | None:
    """The action bounds: the manifest's (the import chose them), with the embodiment's declared physical limits
    where it has them; None: the data's range (data collected by `dmil collect` records its own)."""
    from dmil_deploy.embodiments import embodiment_from_dict

    if "act_low" not in manifest:
        return None
    low, high = list(manifest["act_low"]), list(manifest["act_high"])
    if record.get("embodiment_definition"):
        emb = embodiment_from_dict(record["embodiment_definition"])
        for c, limit in enumerate(emb.action_limits):
            if limit is not None:
                low[c], high[c] = limit
    return low, high
