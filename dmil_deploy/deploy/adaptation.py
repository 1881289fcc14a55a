"""Test-time adaptation: `adapt(bundle, demonstrations, settings) -> HierarchyPolicy`.

Here: the checks of a demonstration (`as_demo`, `validate_demos`), and `adapt` itself, the library's test-time
inner loop (`dmil.adapt_params`: HI then LI on the demonstrations, the same code meta-training's inner loop runs),
whose result is checked before it is returned. Its settings are `dmil_deploy.settings.AdaptSettings`, its report
`deploy.adaptation_report.AdaptationReport`; the policy that acts is `deploy.hierarchy_policy.HierarchyPolicy`.
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from typing import Any

import numpy as np
import torch

from dmil_deploy.algo import dmil
from dmil_deploy.algo.config import LossConfig
from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.data.demos import Demo, demos_to_batch
from dmil_deploy.data.future import conditioned
from dmil_deploy.deploy import generate as gen
from dmil_deploy.deploy.adaptation_report import AdaptationReport
from dmil_deploy.deploy.bundle import OBS_MARGIN_STD, Bundle
from dmil_deploy.deploy.hierarchy_policy import HierarchyPolicy
from dmil_deploy.deploy.retrieval import DEFAULT_WEIGHT, packed
from dmil_deploy.settings import ADAPT_LEVELS, AdaptSettings, InputError, check_backend, spec_lookup

# The bound on each test-time step's gradient norm (per level). Ordinary adaptations stay below it, so they are
# bit-identical to unbounded ones; demonstrations at the edge of the observation limits diverge without it
# (docs/bundle.md has the measurements and how it was set).
MAX_GRAD_NORM = 500.0
# An adaptation whose sub-skill loss on its own demonstrations ends above this multiple of where it started has
# diverged. Over the evaluation draws after/before is at most 0.79 on the training tasks and 1.32 on the others (a
# re-assignment of states between skills can raise it); an adaptation that blows up exceeds it (docs/bundle.md).
DIVERGED_LOSS_RATIO = 10.0


# --------------------------------------------------------------------------------------------------------------
# Validation.


def as_demo(obs: Any, act: Any, where: str) -> Demo:
    """Arrays or nested lists -> a Demo (the server's uploads use it too): numbers, then `Demo`'s own structural
    check, named `where`. What the model needs (sizes, finiteness, range, bounds) is `validate_demos`."""
    try:
        o = np.asarray(obs, dtype=np.float32)
        a = np.asarray(act, dtype=np.float32)
    except (ValueError, TypeError, OverflowError) as err:
        detail = f"{where}: observations and actions must be rectangular number arrays ({err})"
        raise InputError("bad_shape", detail) from err
    return Demo(o, a, where=where)


def as_demos(demonstrations: list) -> list[Demo]:
    """Demos, {"observations", "actions"} dicts or (observations, actions) pairs -> Demos."""
    out = []
    for i, d in enumerate(demonstrations):
        if isinstance(d, Demo):
            out.append(d)
            continue
        obs, act = (d["observations"], d["actions"]) if isinstance(d, dict) else d
        out.append(as_demo(obs, act, f"demonstration {i}"))
    return out


def validate_demos(bundle: Bundle, demos: list[Demo], clip_actions: bool) -> tuple[list[Demo], int]:
    """Check every demonstration against the spec before any work; returns (demos, number of clipped actions)."""
    if not demos:
        raise InputError("empty", "no demonstrations given (need at least one)")
    limits = bundle.spec["adaptation"]
    checked, clipped = [], 0
    for i, d in enumerate(demos):
        if len(d) == 0:
            raise InputError("empty", f"demonstration {i} has no steps")
        if d.observations.shape[1] != bundle.obs_dim:
            raise InputError(
                "bad_size",
                f"demonstration {i}: observations have {d.observations.shape[1]} values per "
                f"step; model {bundle.name!r} expects obs_dim={bundle.obs_dim}",
            )
        if d.actions.shape[1] != bundle.act_dim:
            raise InputError(
                "bad_size",
                f"demonstration {i}: actions have {d.actions.shape[1]} values per step; "
                f"model {bundle.name!r} expects act_dim={bundle.act_dim}",
            )
        if len(d) < limits["min_length"]:
            raise InputError("too_short", f"demonstration {i} has {len(d)} steps; at least {limits['min_length']}")
        if len(d) > limits["max_length"]:
            raise InputError("too_long", f"demonstration {i} has {len(d)} steps; at most {limits['max_length']}")
        for name, arr in (("observations", d.observations), ("actions", d.actions)):
            if not np.isfinite(arr).all():
                step = int(np.argwhere(~np.isfinite(arr))[0][0])
                raise InputError("non_finite", f"demonstration {i}: {name} contain NaN or inf (first at step {step})")
        check_obs_range(bundle, d.observations, f"demonstration {i}")
        outside = (d.actions < bundle.act_low) | (d.actions > bundle.act_high)
        if outside.any():
            if not clip_actions:
                step, ch = (int(v) for v in np.argwhere(outside)[0])
                raise InputError(
                    "out_of_bounds",
                    f"demonstration {i}: action {d.actions[step, ch]:.4g} at step {step}, "
                    f"channel {ch} is outside [{bundle.act_low[ch]:.4g}, {bundle.act_high[ch]:.4g}] "
                    "(set clip_actions to clip instead)",
                )
            clipped += int(outside.sum())
            d = Demo(d.observations, np.clip(d.actions, bundle.act_low, bundle.act_high), d.info)
        checked.append(d)
    if clipped:
        warnings.warn(f"clipped {clipped} demonstration action values to the action bounds", stacklevel=3)
    return checked, clipped


def clips_actions(bundle: Bundle, settings: AdaptSettings) -> bool:
    """Whether out-of-bounds demonstration actions are clipped (True) or refused: the request's choice, else the
    bundle's default (refuse)."""
    if settings.clip_actions is not None:
        return settings.clip_actions
    return bool(bundle.spec["adaptation"].get("clip_actions", False))


def check_obs_range(bundle: Bundle, obs: np.ndarray, where: str) -> None:
    """Refuse (out_of_range) observations beyond the bundle's limits, naming the dimensions: adaptation on
    them is not meaningful, and far outside the training range its gradients diverge."""
    limits = bundle.limits
    outside = (obs < limits.obs_low) | (obs > limits.obs_high)
    if not outside.any():
        return
    names = bundle.obs_names
    dims = np.flatnonzero(outside.any(0))
    parts = []
    for j in dims[:5]:
        step = int(np.flatnonzero(outside[:, j])[0])
        parts.append(
            f"{j} ({names[j]}) = {obs[step, j]:.4g} at step {step}, limits "
            f"[{limits.obs_low[j]:.4g}, {limits.obs_high[j]:.4g}]"
        )
    more = f" and {len(dims) - 5} more" if len(dims) > 5 else ""
    recorded = bundle.spec.get("obs_limits") or {}
    least = {k["kind"]: k["least_margin"] for k in (recorded.get("kinds") or {}).values()}
    kinds = "".join(f", {kind} slots by at least {value:g}" for kind, value in sorted(least.items()))
    kinds += "".join(f", {slot} by at least {v:g}" for slot, v in sorted((recorded.get("least_margin") or {}).items()))
    slot_of = slot_names(bundle.spec)
    slots = sorted({slot_of[j] for j in dims})
    raise InputError(
        "out_of_range",
        f"{where}: observations outside the model's limits (its training range widened by "
        f"{recorded.get('margin_std', OBS_MARGIN_STD):g} training stds{kinds}) in {len(dims)} dimension(s): "
        + "; ".join(parts)
        + more
        + f"; slot(s) {', '.join(slots)}. To adapt on such states, train the model on "
        'demonstrations that reach them, or widen those slots\' limits: give each a "least_margin" (in its own '
        "units) in the embodiment file and export the bundle again with it (dmil export BUNDLE --embodiment FILE "
        "--out NEW; the weights stay as they are)",
    )


def slot_names(spec: dict) -> list[str]:
    """The observation slot of each dimension (the spec's obs_keys; one `state` slot if it has none)."""
    keys = spec.get("obs_keys") or [{"key": "state", "dim": int(spec["obs_dim"])}]
    return [k["key"] for k in keys for _ in range(int(k["dim"]))]


def outside_training_range(bundle: Bundle, demos: list[Demo]) -> list[str]:
    """Names of the observation dimensions where the demonstrations leave the training range (`obs_bounds`)."""
    low = np.asarray(bundle.spec["obs_bounds"]["low"], np.float32)
    high = np.asarray(bundle.spec["obs_bounds"]["high"], np.float32)
    obs = np.concatenate([d.observations for d in demos])
    names = bundle.obs_names
    return [names[j] for j in np.flatnonzero(((obs < low) | (obs > high)).any(0))]


def demo_digest(demos: list[Demo]) -> str:
    h = hashlib.sha256()
    for d in demos:
        h.update(np.ascontiguousarray(d.observations, np.float32).tobytes())
        h.update(np.ascontiguousarray(d.actions, np.float32).tobytes())
    return "sha256:" + h.hexdigest()


# --------------------------------------------------------------------------------------------------------------
# Adaptation.


def _losses(bundle: Bundle, params: LevelParams, batch, losses: LossConfig) -> tuple[float, float]:
    with torch.no_grad():
        targets = dmil.high_targets(bundle.model, params.skills, batch, losses)
        hl = dmil.high_loss(bundle.model, params.high, batch, targets, losses.continuity)
        assign = dmil.skill_assignment(bundle.model, params.high, batch, losses)
        ll = dmil.low_loss(bundle.model, params.skills, batch, assign, losses.soft)
    return float(hl), float(ll)


def adapt(
    bundle: Bundle, demonstrations: list, settings: AdaptSettings | None = None, backend: str = "auto"
) -> HierarchyPolicy:
    """HI then LI on one (or a few) demonstrations. Deterministic for a given seed. Bad input raises InputError
    before any work, and nothing about the bundle changes. The result is checked before it is returned: an
    adaptation that diverged (non-finite weights, losses or actions) raises InputError("diverged"). `backend`:
    how the adapted policy computes actions (auto: the fastest, measured)."""
    settings = (settings or AdaptSettings()).check()
    check_backend(backend)
    demos, clipped = validate_demos(bundle, as_demos(demonstrations), clips_actions(bundle, settings))
    params, report = adapt_validated(bundle, demos, settings, clipped)
    return checked_policy(bundle, params, report, demos, backend)


def adapt_validated(
    bundle: Bundle, demos: list[Demo], settings: AdaptSettings, clipped: int = 0
) -> tuple[LevelParams, AdaptationReport]:
    """The adaptation itself, on demonstrations that `validate_demos` has checked (and clipped `clipped` action
    values of): the adapted parameters and the report, checked for divergence (non-finite weights or losses, a loss
    that rose). The server validates a request's demonstrations once, then runs this in its adaptation worker."""
    settings = settings.check()
    defaults = bundle.spec["adaptation"]
    steps = int(defaults["steps"] if settings.steps is None else settings.steps)
    lr = float(defaults["lr"] if settings.lr is None else settings.lr)
    seed = int(defaults["seed"] if settings.seed is None else settings.seed)
    max_norm = float(defaults.get("max_grad_norm", MAX_GRAD_NORM))
    if settings.levels is None:  # the variant's levels, as the spec records them
        adapt_high = bool(defaults.get("adapt_high", bundle.config.adapt_high))
        adapt_low = bool(defaults.get("adapt_low", bundle.config.adapt_low))
    else:
        adapt_high, adapt_low = ADAPT_LEVELS[settings.levels]
    # Everything adaptation reads comes from the spec's adaptation section; the training config (provenance) is
    # the fallback for bundles written before a value was recorded there.
    temperature = defaults.get("soft_temperature", bundle.config.soft_temperature)
    losses = LossConfig(defaults["em"], temperature, defaults["continuity"])
    start = time.perf_counter()
    torch.manual_seed(seed)
    generated, records = generated_demos(bundle, demos, settings.generate or 0, seed)
    window = settings.window if settings.window is not None else defaults.get("window")  # None: whole
    batch = demos_to_batch(windows(network_inputs(bundle, demos + generated), window), bundle.normalizer)
    retrieved, weight, retrieval = retrieved_demos(bundle, demos, settings)
    if retrieved:  # the retrieved segments' rows after the demonstrations', as long as theirs
        batch = batch.joined(packed(retrieved, bundle.normalizer, batch.mask.shape[1], weight))
    before = _losses(bundle, bundle.params, batch, losses)
    lam = dmil.adapt_params(bundle.model, batch, losses, steps, lr, adapt_high, adapt_low, max_norm)
    check_finite_params(lam, "the adapted weights")
    after = _losses(bundle, lam, batch, losses)
    usage = dmil.skill_assignment(bundle.model, lam.high, batch, losses).mul(batch.flat_mask[:, None]).sum(0)
    report = AdaptationReport(
        steps=steps,
        lr=lr,
        seed=seed,
        demos=len(demos),
        demo_steps=int(sum(len(d) for d in demos)),
        high_loss_before=before[0],
        high_loss_after=after[0],
        low_loss_before=before[1],
        low_loss_after=after[1],
        skill_usage=(usage / usage.sum()).tolist(),
        switch_rate=dmil.switch_rate(bundle.model, lam.high, batch),
        wall_time_s=time.perf_counter() - start,
        demo_digest=demo_digest(demos),
        clipped_actions=clipped,
        levels=settings.levels or "variant",
        outside_training_range=outside_training_range(bundle, demos),
        generated=records,
        retrieved=retrieval,
        lookup=lookup_select(bundle, settings),
    )
    check_converged(before, after, (report.switch_rate, *report.skill_usage))
    return lam, report


def generated_demos(bundle: Bundle, demos: list[Demo], count: int, seed: int) -> tuple[list[Demo], list[dict]]:
    """`count` demonstrations generated from each given one at new object and goal positions (targets drawn from
    `seed` within the training range of those slots), from the bundle and the demonstrations alone; and what was
    made of each. InputError("generation_unavailable") for a robot whose embodiment declares no frames."""
    if count == 0:
        return [], []
    try:
        layout = gen.layout_from_spec(bundle.spec)
    except gen.GenerationUnavailable as err:
        raise InputError("generation_unavailable", f"settings.generate: {err}") from None
    low, high = (np.asarray(bundle.spec["obs_bounds"][k], np.float64) for k in ("low", "high"))
    made, records = [], []
    for i, demo in enumerate(demos):
        pairs, record = gen.generate_around(demo.observations, demo.actions, layout, low, high, count, seed * 1000 + i)
        made += [Demo(obs, act, {"generated_from": i}) for obs, act in pairs]
        records.append(record.to_dict())
    return made, records


def retrieved_demos(
    bundle: Bundle, demos: list[Demo], settings: AdaptSettings
) -> tuple[list[Demo], float, dict | None]:
    """The segments of the bundle's index nearest to each demonstration given (`settings.retrieve` per
    demonstration, each once), their weight, and the report's record (None: none asked for)."""
    count = settings.retrieve or 0
    if not count:
        return [], 1.0, None
    if bundle.retrieval is None:
        raise InputError(
            "retrieval_unavailable",
            f"settings.retrieve: model {bundle.name!r} carries no retrieval index (export it with --retrieval-index)",
        )
    weight = DEFAULT_WEIGHT if settings.retrieve_weight is None else float(settings.retrieve_weight)
    chosen: dict[int, tuple[Demo, float]] = {}
    for demo in demos:
        for segment, dist in zip(*bundle.retrieval.nearest(bundle.normalizer, demo, count), strict=True):
            chosen.setdefault(segment.info["retrieved"], (segment, float(dist)))
    distances = [dist for _, dist in chosen.values()]
    record = {"segments": len(chosen), "weight": weight, "distance_median": float(np.median(distances)),
              "distance_max": float(np.max(distances))}  # fmt: skip
    return [segment for segment, _ in chosen.values()], weight, record


def windows(demos: list[Demo], window: int | None) -> list[Demo]:
    """The demonstrations as the adaptation batch's rows: whole (window None), or cut into consecutive windows of
    `window` steps (the last one shorter), as meta-training's segments are."""
    if window is None:
        return demos
    return [Demo(d.observations[s : s + window], d.actions[s : s + window]) for d in demos
            for s in range(0, len(d), window)]  # fmt: skip


def lookup_select(bundle: Bundle, settings: AdaptSettings) -> str | None:
    """How a conditioned hierarchy's lookup will pick its demonstration: the request's, else the spec's (None: the
    hierarchy is not conditioned)."""
    cond = bundle.spec.get("conditioning")
    return (settings.lookup or spec_lookup(cond)) if cond else None


def network_inputs(bundle: Bundle, demos: list[Demo]) -> list[Demo]:
    """The demonstrations as the networks read them: as they are, or, for a hierarchy conditioned on a future
    state, with each one's own state `horizon` steps later appended (data/future.py)."""
    if bundle.normalizer.condition is None:
        return demos
    return conditioned(demos, int(bundle.spec["conditioning"]["horizon"]), bundle.normalizer.condition)


def checked_policy(
    bundle: Bundle, params: LevelParams, report: AdaptationReport, demos: list[Demo], backend: str
) -> HierarchyPolicy:
    """The policy that will act, checked on the demonstrations' states (finite actions, InputError otherwise); a
    conditioned one looks its condition up in these demonstrations (the posted ones, not the generated)."""
    lookup = bundle.lookup([d.observations for d in demos], select=report.lookup)
    policy = HierarchyPolicy(bundle, params, report, backend=backend, lookup=lookup)
    policy.check_on(np.concatenate([d.observations for d in demos]))
    return policy


def check_converged(before: tuple[float, float], after: tuple[float, float], others: tuple[float, ...] = ()) -> None:
    """Raise InputError("diverged") unless the (high, low) losses before and after adaptation and the `others` it
    reports are finite and the sub-skills' loss ended below DIVERGED_LOSS_RATIO times where it started."""
    if not all(math.isfinite(v) for v in (*before, *after, *others)):
        raise InputError("diverged", f"adaptation diverged: non-finite losses {before} -> {after}; nothing installed")
    if after[1] > DIVERGED_LOSS_RATIO * before[1] + 1e-6:
        raise InputError(
            "diverged",
            f"adaptation diverged: the sub-skills' imitation loss on the demonstrations rose from {before[1]:.4g} "
            f"to {after[1]:.4g} (lower the lr or the steps); nothing installed",
        )


def check_finite_params(params: LevelParams, what: str) -> None:
    bad = [f"{level}.{n}" for level, p in (("high", params.high), ("skills", params.skills)) for n, t in p.items()
           if not bool(torch.isfinite(t).all())]  # fmt: skip
    if bad:
        raise InputError("diverged", f"{what} hold NaN or inf ({', '.join(bad[:4])}); nothing installed")
