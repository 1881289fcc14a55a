"""Bundles: what training hands to the robot, and what the server loads.

A bundle is a directory of exactly three files:

    spec.json            format version, embodiment, dims, names, bounds, observation limits, obs_keys, channels,
                         hold_action, K, architecture, normalisation, control rate, default adaptation settings,
                         provenance
    weights.safetensors  the hierarchy's parameters (the meta-trained ones, or an adapted policy's)
    hierarchy.onnx       one graph: raw observation -> normalisation, skill choice, the skill's action, clipping;
                         outputs action, skill, skill_probs

Loading needs only the runtime dependencies (numpy, torch, safetensors; onnxruntime for the ONNX backend), never
a simulator, and refuses with a clear message: a missing or extra file, an unknown format version, dims that
disagree between spec and weights, NaN weights, anything that would need pickle.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dmil_deploy.algo.config import TrainConfig
from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.algo.networks import Hierarchy
from dmil_deploy.data.demos import Normalizer
from dmil_deploy.data.future import LOOKUP_WINDOW, FutureLookup
from dmil_deploy.deploy.graph import Limits
from dmil_deploy.deploy.retrieval import FILE as RETRIEVAL_FILE
from dmil_deploy.deploy.retrieval import RetrievalIndex, RetrievalOptions, load_index, retrieval_index
from dmil_deploy.embodiments import EMBODIMENTS, SLOT_KINDS, Embodiment, EmbodimentMismatch, check_spec, parse_key
from dmil_deploy.protocol import channel_kinds
from dmil_deploy.settings import ADAPT_LEVELS, DEFAULT_LOOKUP, LOOKUP_SELECT, spec_lookup

FORMAT = "dmil-bundle/1"
FILES = ("spec.json", "weights.safetensors", "hierarchy.onnx")
# What a bundle may also hold: its index of training segments (deploy/retrieval.py), if exported with one
OPTIONAL_FILES = (RETRIEVAL_FILE,)
ALL_FILES = FILES + OPTIONAL_FILES
# How far outside the training range (`obs_bounds`) an observation may lie, in units of the training std of its
# dimension: the observation limits. A demonstration with a value beyond them is refused (out_of_range) and the
# serving graph clamps observations to them. Set on the training tasks' demonstrations (docs/bundle.md).
OBS_MARGIN_STD = 10.0


SCHEDULE_KEYS = ("steps", "lr", "window")  # the adaptation defaults a re-export may set (window: whole if absent)


class BundleError(ValueError):
    """A bundle that cannot be loaded; the message says which file and why."""


@dataclass
class Bundle:
    path: Path | None
    spec: dict[str, Any]
    config: TrainConfig
    model: Hierarchy
    params: LevelParams
    normalizer: Normalizer
    act_low: np.ndarray
    act_high: np.ndarray
    limits: Limits  # what acting clamps observations and actions to (`spec_limits`)
    digest: str = ""  # the sha256 of its files as loaded (`bundle_digest`): with the name, what identifies it
    retrieval: RetrievalIndex | None = None  # its index of training segments, keyed (None: exported without one)

    @property
    def name(self) -> str:
        return self.spec["name"]

    @property
    def obs_dim(self) -> int:
        return int(self.spec["obs_dim"])

    @property
    def act_dim(self) -> int:
        return int(self.spec["act_dim"])

    @property
    def hold_action(self) -> np.ndarray:
        return np.asarray(self.spec["hold_action"], dtype=np.float32)

    @property
    def obs_names(self) -> list[str]:
        return self.spec.get("obs_names") or [f"obs[{j}]" for j in range(self.obs_dim)]

    def lookup(
        self,
        demos: list[np.ndarray] | None = None,
        states: list[np.ndarray] | None = None,
        select: str | None = None,
    ) -> FutureLookup | None:
        """A conditioned hierarchy's future-state lookup (data/future.py) in these demonstrations' observations, or
        in these `states` (the condition's dimensions of them), or, without either, in the states the spec records
        (an adapted policy's bundle); None: the hierarchy is not conditioned, or there are none. `select`: how it
        picks the demonstration (settings.LOOKUP_SELECT; None: the spec's)."""
        cond, dims = self.spec.get("conditioning"), self.normalizer.condition
        if not cond or dims is None:
            return None
        std = np.asarray(self.normalizer.obs_std, np.float32)[dims]
        window = int(cond.get("window", LOOKUP_WINDOW))
        select = select or spec_lookup(cond)
        if demos is not None:
            states = [np.asarray(obs, np.float32)[:, dims] for obs in demos]
        elif states is None and cond.get("states"):
            states = [np.asarray(s, np.float32) for s in cond["states"]]
        if not states:
            return None
        if bad_states(states, len(dims)) is not None:
            raise BundleError(f"the lookup's demonstration states must be finite [T, {len(dims)}] arrays")
        return FutureLookup(states, dims, int(cond["horizon"]), std, window, select)


def conditioning_of(cfg: TrainConfig) -> dict[str, Any]:
    """A conditioned hierarchy's `conditioning` in a new spec."""
    return {"horizon": cfg.future_horizon, "window": LOOKUP_WINDOW, "select": DEFAULT_LOOKUP}


def obs_limits_of(
    obs_bounds: dict, norm: Normalizer, margin: float = OBS_MARGIN_STD, emb: Embodiment | None = None
) -> dict[str, Any]:
    """The observation limits: the training range widened by `margin` training stds on each side, and at least by
    the least margin of the dimension's slot kind (`emb`), but never past what the value can physically be."""
    bounds_low, bounds_high = (np.asarray(obs_bounds[k], np.float64) for k in ("low", "high"))
    std = np.asarray(norm.obs_std, np.float64)
    low, high = bounds_low - margin * std, bounds_high + margin * std
    out: dict[str, Any] = {"margin_std": margin}
    if emb is not None and emb.obs_dim == len(std) and emb.widens_limits:
        least, physical_low, physical_high = emb.slot_kinds()
        low = np.maximum(np.minimum(low, bounds_low - least), np.minimum(physical_low, bounds_low))
        high = np.minimum(np.maximum(high, bounds_high + least), np.maximum(physical_high, bounds_high))
        if emb.obs_kinds:
            out["kinds"] = {key: {"kind": kind, **vars(SLOT_KINDS[kind])} for key, kind in emb.obs_kinds}
        if emb.obs_least_margin:
            out["least_margin"] = dict(emb.obs_least_margin)  # the slots' own, from the embodiment file
    return {"low": low.astype(np.float32).tolist(), "high": high.astype(np.float32).tolist(), **out}


def spec_limits(spec: dict[str, Any]) -> Limits:
    """What a spec's serving graph clamps to; bundles written before observation limits existed get the default
    margin."""
    lim = spec.get("obs_limits") or obs_limits_of(spec["obs_bounds"], Normalizer.from_dict(spec["normalization"]))
    return Limits.of(lim["low"], lim["high"], spec["act_bounds"]["low"], spec["act_bounds"]["high"])


def code_version() -> str:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(
            ["git", "-C", str(here), "describe", "--always", "--dirty"], capture_output=True, text=True, timeout=5
        )
        if out.returncode == 0:
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import version

    return f"dmil-deploy {version('dmil-deploy')}"


def adaptation_defaults(cfg: TrainConfig) -> dict[str, Any]:
    """Every value test-time adaptation reads, recorded in the spec (the training config is only provenance)."""
    adapt = cfg.adapt
    high, low = ADAPT_LEVELS[adapt.levels] if adapt.levels else (cfg.adapt_high, cfg.adapt_low)
    return {
        "steps": adapt.steps,
        "lr": adapt.lr,
        "seed": adapt.seed,
        "continuity": cfg.continuity,
        "em": cfg.em,
        "soft_temperature": cfg.soft_temperature,
        "adapt_high": high,
        "adapt_low": low,
        "clip_actions": bool(adapt.clip_actions),
        "min_length": 2,
        "max_length": 2000,
    }


def build_spec(
    name: str,
    cfg: TrainConfig,
    emb: Embodiment,
    norm: Normalizer,
    obs_bounds,
    act_bounds,
    control_rate_hz: float,
    provenance: dict[str, Any],
) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "name": name,
        **emb.to_spec(),
        "obs_dim": emb.obs_dim,
        "act_dim": len(emb.act_names),
        "obs_bounds": {"low": list(obs_bounds[0]), "high": list(obs_bounds[1])},
        "obs_limits": obs_limits_of({"low": obs_bounds[0], "high": obs_bounds[1]}, norm, emb=emb),
        "act_bounds": {"low": list(act_bounds[0]), "high": list(act_bounds[1])},
        "num_skills": cfg.num_skills,
        "architecture": {
            "high_hidden": list(cfg.hidden_sizes),
            "skill_hidden": list(cfg.hidden_sizes),
            "activation": "relu",
        },
        "normalization": norm.to_dict(),  # with `features` (the obs_features' rows over the observation), if any
        **({"obs_features": list(cfg.obs_differences)} if cfg.obs_differences else {}),
        # the future state both levels take (data/future.py): its horizon, the lookup's window and select while acting
        **({"conditioning": conditioning_of(cfg)} if cfg.future_horizon else {}),
        "control_rate_hz": control_rate_hz,
        "adaptation": adaptation_defaults(cfg),
        "training_config": cfg.to_dict(),
        "provenance": provenance,
    }


def write_bundle(
    out: str | Path,
    spec: dict[str, Any],
    model: Hierarchy,
    params: LevelParams,
    optional: dict[str, bytes] | None = None,
) -> Path:
    """Write spec, weights and ONNX (and `optional`, by name: OPTIONAL_FILES' contents) into a temp directory, then
    move it into place (no half-written bundle)."""
    from dmil_deploy.deploy.graph import export_onnx

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise BundleError(f"{out} exists and is not empty; choose another --out or remove it")
    norm = Normalizer.from_dict(spec["normalization"])
    limits = spec_limits(spec)
    tensors = params.flat()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        save_file(tensors, str(tmp / "weights.safetensors"))
        export_onnx(params, norm, limits, tmp / "hierarchy.onnx")
        (tmp / "spec.json").write_text(json.dumps(spec, indent=1))
        for name, content in (optional or {}).items():
            if name not in OPTIONAL_FILES:
                raise ValueError(f"{name} is not one of a bundle's optional files {list(OPTIONAL_FILES)}")
            (tmp / name).write_bytes(content)
        for f in files_of(tmp):
            with open(tmp / f, "rb") as fh:
                os.fsync(fh.fileno())
            os.chmod(tmp / f, 0o644)
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; a bundle is meant to be shared
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def initialised_bundle(
    out: str | Path,
    cfg: TrainConfig,
    emb: Embodiment,
    norm: Normalizer | None = None,
    obs_bound: float = 10.0,
    control_rate_hz: float = 80.0,
    seed: int = 0,
    provenance: dict[str, Any] | None = None,
) -> Path:
    """A bundle of freshly initialised (untrained) weights for `emb`: what loop tests and benchmarks serve, since
    they measure the plumbing, not a policy's skill. The provenance says so."""
    obs_dim, act_dim = emb.obs_dim, len(emb.act_names)
    torch.manual_seed(seed)
    norm = norm or Normalizer(
        np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32),
        np.zeros(act_dim, np.float32), np.ones(act_dim, np.float32),
    )  # fmt: skip
    if cfg.future_horizon and norm.condition is None:  # conditioned on the whole future state
        norm = dataclasses.replace(norm, condition=np.arange(obs_dim))
    model = Hierarchy(norm.in_dim, act_dim, cfg.num_skills, cfg.hidden_sizes, cfg.hidden_sizes)
    obs_bounds = ([-obs_bound] * obs_dim, [obs_bound] * obs_dim)
    act_bounds = ([-1.0] * act_dim, [1.0] * act_dim)
    spec = build_spec(
        Path(out).name, cfg, emb, norm, obs_bounds, act_bounds, control_rate_hz,
        {"initialised_weights": True, "seed": seed, **(provenance or {})},
    )  # fmt: skip
    return write_bundle(out, spec, model, LevelParams(*model.split_params()))


def reexport_bundle(
    source: str | Path,
    out: str | Path,
    name: str | None = None,
    emb: Embodiment | None = None,
    schedule: dict[str, Any] | None = None,
    retrieval: RetrievalOptions | None = None,
) -> Path:
    """`dmil export BUNDLE`: a bundle written again by this version, weights and normaliser unchanged; its
    observation limits (and the ONNX graph's observation clamp) are computed again by this version's rule, with the
    margin the bundle recorded and the slot kinds and least margins of its embodiment: the registered one of its
    name, or `emb` (a file of the same embodiment with other margins: how a slot's limits are widened). `schedule`
    ({"steps", "lr", "window"}, any of them): new defaults of test-time adaptation, with `schedule["chosen_on"]`
    saying how they were chosen (recorded in the spec's provenance). `retrieval`: with an index of its training tasks'
    demonstrations (those its provenance names), made again if it had one; its other optional files are kept."""
    bundle = load_bundle(source)
    spec = json.loads(json.dumps(bundle.spec))
    margin = float((spec.get("obs_limits") or {}).get("margin_std", OBS_MARGIN_STD))
    if emb is None:
        emb = EMBODIMENTS.get(parse_key(spec.get("embodiment", "generic"))[0])
    else:
        try:
            check_spec(spec, emb)
        except EmbodimentMismatch as err:
            raise BundleError(f"{source}: {err}") from None
    spec["obs_limits"] = obs_limits_of(spec["obs_bounds"], bundle.normalizer, margin, emb)
    if emb is not None:  # what the embodiment says of the channels: their kinds and what an absolute one holds at
        spec["obs_kinds"], spec["channels"] = dict(emb.obs_kinds), emb.channels()
        # and of the slots: their frames and the action model, which the server's demonstration generation reads
        spec["obs_keys"] = emb.spec_obs_keys()
        spec.pop("action_model", None)
        if emb.action_model is not None:
            spec["action_model"] = emb.action_model.to_dict()
    spec["name"] = name or spec["name"]
    if schedule:
        unknown = sorted(set(schedule) - {*SCHEDULE_KEYS, "chosen_on"})
        if unknown:
            raise BundleError(f"a test-time schedule has steps, lr, window and chosen_on, not {unknown}")
        before = {k: spec["adaptation"][k] for k in SCHEDULE_KEYS if k in spec["adaptation"]}
        spec["adaptation"] |= {k: v for k, v in schedule.items() if k in SCHEDULE_KEYS and v is not None}
        earlier = spec["provenance"].get("schedule")  # a schedule chosen before this one stays on record
        spec["provenance"]["schedule"] = {"before": before, "chosen_on": schedule.get("chosen_on")} | (
            {"earlier": earlier} if earlier else {}
        )
    kept = {name: (bundle.path / name).read_bytes() for name in files_of(bundle.path) if name in OPTIONAL_FILES}
    if retrieval is not None:
        made = spec["provenance"]
        add_retrieval(spec, kept, made.get("tasks") or [], retrieval.data or made.get("data"), bundle.config.seed,
                      retrieval.max_segments)  # fmt: skip
    return write_bundle(out, spec, bundle.model, bundle.params, kept)


def add_retrieval(
    spec: dict[str, Any], optional: dict[str, bytes], tasks: list[str], data: str | None, seed: int, most: int
) -> None:
    """A spec's `retrieval` record, and the index file among the `optional` files to write beside it: the
    segments of these training tasks' demonstrations in `data` (deploy/retrieval.py)."""
    if spec.get("conditioning"):
        raise BundleError("a hierarchy conditioned on a future state cannot carry a retrieval index")
    index, spec["retrieval"] = retrieval_index(tasks, data, seed, most)
    optional[RETRIEVAL_FILE] = index.to_bytes()


def files_of(path: str | Path) -> tuple[str, ...]:
    """A bundle directory's files: the three every bundle holds, then each optional one it holds."""
    return FILES + tuple(name for name in OPTIONAL_FILES if (Path(path) / name).is_file())


def bundle_digest(path: str | Path) -> str:
    """The content hash of a bundle directory: sha256 over each file's name, length and bytes, in `files_of`'s
    order (a bundle without optional files hashes as it always did)."""
    h = hashlib.sha256()
    for name in files_of(path):
        data = (Path(path) / name).read_bytes()
        h.update(b"%s\0%d\0" % (name.encode(), len(data)))
        h.update(data)
    return h.hexdigest()


def bad_states(states: list, width: int) -> int | None:
    """The index of the first of a lookup's demonstration states that is not a finite [T >= 1, width] array."""
    for i, one in enumerate(states):
        shape = np.shape(one)
        if len(shape) != 2 or shape[0] < 1 or shape[1] != width or not np.isfinite(one).all():
            return i
    return None


def lookup_bytes(lookup: FutureLookup) -> bytes:
    """A lookup's demonstration states as safetensors bytes (`states.0`, `states.1`, ...), its select in the
    metadata: what the server keeps beside an adapted version's weights (`lookup_states` reads them back)."""
    from safetensors.numpy import save

    tensors = {f"states.{i}": np.ascontiguousarray(s, np.float32) for i, s in enumerate(lookup.states)}
    return save(tensors, metadata={"select": lookup.select})


def lookup_states(path: str | Path) -> tuple[list[np.ndarray], str | None]:
    """The demonstration states `lookup_bytes` wrote to `path`, in order, and the select it recorded (None: a
    file written before lookups recorded it)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="np") as f:
        select = (f.metadata() or {}).get("select")
        return [f.get_tensor(f"states.{i}") for i in range(len(f.keys()))], select


def check_conditioning(spec: dict[str, Any], norm: Normalizer) -> None:
    """A conditioned hierarchy's spec says so in both places (its normaliser's `condition`, its `conditioning`), with
    condition dimensions of the observation, a horizon from 1, and recorded demonstration states of those dims."""
    cond, dims, obs_dim = spec.get("conditioning"), norm.condition, int(spec["obs_dim"])
    if (cond is None) != (dims is None):
        raise BundleError("spec.json: 'conditioning' and the normalisation's 'condition' come together or not at all")
    if cond is None:
        return
    horizon, window = cond.get("horizon"), cond.get("window", LOOKUP_WINDOW)
    if type(horizon) is not int or horizon < 1 or type(window) is not int or window < 1:
        raise BundleError("spec.json: conditioning.horizon and conditioning.window must be whole numbers from 1")
    if spec_lookup(cond) not in LOOKUP_SELECT:
        raise BundleError(f"spec.json: conditioning.select must be one of {sorted(LOOKUP_SELECT)}")
    if len(dims) == 0 or dims.min() < 0 or dims.max() >= obs_dim:
        raise BundleError(f"spec.json: the normalisation's condition must be observation dimensions in [0, {obs_dim})")
    bad = bad_states(cond.get("states") or [], len(dims))
    if bad is not None:
        raise BundleError(f"spec.json: conditioning.states[{bad}] must be finite [T, {len(dims)}] states")


def load_bundle(path: str | Path) -> Bundle:
    path = Path(path)
    if not path.is_dir():
        raise BundleError(f"{path}: not a bundle directory")
    present = {p.name for p in path.iterdir() if not p.name.startswith(".")}
    missing, extra = sorted(set(FILES) - present), sorted(present - set(ALL_FILES))
    if missing:
        raise BundleError(f"{path}: missing file(s) {missing} (a bundle holds {list(FILES)})")
    if extra:
        raise BundleError(
            f"{path}: unexpected file(s) {extra} (a bundle holds {list(FILES)}, and may hold {list(OPTIONAL_FILES)}; "
            "no pickle)"
        )
    try:
        spec = json.loads((path / "spec.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BundleError(f"{path / 'spec.json'}: not valid JSON ({err})") from err
    if spec.get("format") != FORMAT:
        raise BundleError(f"{path / 'spec.json'}: unknown format version {spec.get('format')!r} (expected {FORMAT!r})")
    try:
        tensors = load_file(str(path / "weights.safetensors"))
    except (SafetensorError, OSError, ValueError) as err:
        raise BundleError(f"{path / 'weights.safetensors'}: not a safetensors file ({err})") from err
    bundle = bundle_from_parts(spec, tensors, path)
    bundle.retrieval = retrieval_of(bundle, path)
    bundle.digest = bundle_digest(path)
    return bundle


def retrieval_of(bundle: Bundle, path: Path) -> RetrievalIndex | None:
    """The bundle's index of training segments, keyed with its normaliser; the spec's `retrieval` and the file
    come together or not at all."""
    file, recorded = path / RETRIEVAL_FILE, bundle.spec.get("retrieval")
    if file.is_file() != (recorded is not None):
        raise BundleError(f"{path}: spec.json's 'retrieval' and {RETRIEVAL_FILE} come together or not at all")
    if recorded is None:
        return None
    if bundle.normalizer.condition is not None:
        raise BundleError(f"{path}: a hierarchy conditioned on a future state cannot carry a retrieval index")
    try:
        return load_index(file, bundle.obs_dim, bundle.act_dim).keyed(bundle.normalizer)
    except (SafetensorError, OSError, ValueError) as err:
        raise BundleError(f"{file}: not this bundle's retrieval index ({err})") from err


def bundle_from_parts(spec: dict[str, Any], tensors: dict[str, torch.Tensor], path: Path | None = None) -> Bundle:
    where = path / "weights.safetensors" if path else "weights"
    try:
        cfg = TrainConfig.from_dict(spec["training_config"], ignore_unknown=True)
        obs_dim, act_dim, k = int(spec["obs_dim"]), int(spec["act_dim"]), int(spec["num_skills"])
        norm = Normalizer.from_dict(spec["normalization"])
        low = np.asarray(spec["act_bounds"]["low"], np.float32)
        high = np.asarray(spec["act_bounds"]["high"], np.float32)
        limits = spec_limits(spec)
        channel_kinds(spec)
    except (KeyError, TypeError, ValueError) as err:
        raise BundleError(f"spec.json: missing or malformed field ({err})") from err
    if cfg.num_skills != k or len(low) != act_dim or len(high) != act_dim or len(norm.obs_mean) != obs_dim:
        raise BundleError("spec.json: num_skills, bounds or normalisation disagree with obs_dim/act_dim")
    if (
        limits.obs_low.shape != (obs_dim,)
        or limits.obs_high.shape != (obs_dim,)
        or (limits.obs_low > limits.obs_high).any()
    ):
        raise BundleError(f"spec.json: obs_limits must be {obs_dim} values low <= high on each side")
    try:
        check_spec(spec)
    except EmbodimentMismatch as err:
        raise BundleError(f"{path or 'the bundle'}: {err}") from None
    if len(spec.get("hold_action", [])) != act_dim:
        raise BundleError(f"spec.json: hold_action must have act_dim={act_dim} values")
    check_conditioning(spec, norm)
    model = Hierarchy(
        norm.in_dim, act_dim, k, tuple(spec["architecture"]["high_hidden"]), tuple(spec["architecture"]["skill_hidden"])
    )
    expected = {f"high.{n}": p.shape for n, p in model.high.named_parameters()}
    expected |= {f"skills.{n}": p.shape for n, p in model.skills.named_parameters()}
    if set(tensors) != set(expected):
        raise BundleError(
            f"{where}: tensor names do not match the spec's architecture "
            f"(missing {sorted(set(expected) - set(tensors))}, extra {sorted(set(tensors) - set(expected))})"
        )
    wrong = [n for n, shape in expected.items() if tuple(tensors[n].shape) != tuple(shape)]
    if wrong:
        raise BundleError(
            f"{where}: shapes disagree with the spec (obs_dim={obs_dim}, act_dim={act_dim}, K={k}) for {wrong}"
        )
    bad = [n for n, t in tensors.items() if not bool(torch.isfinite(t).all())]
    if bad:
        raise BundleError(f"{where}: NaN or inf in {bad}")
    params = LevelParams.from_flat({n: t.float() for n, t in tensors.items()})
    model.load_split_params(params.high, params.skills)
    return Bundle(path, spec, cfg, model, LevelParams(*model.split_params()), norm, low, high, limits)
