"""Single-observation act latency per backend, and one-shot adaptation wall time.

For the paper's network size (3x512) and the `cpu` preset's (3x256), K=3, Meta-world's Sawyer (39-d obs, 4-d
actions): a bundle is exported and loaded through the real code path (weights as initialised: latency and
adaptation time do not depend on the values). Observations are real Meta-world states from data/ML10 when it
exists (`dmil collect metaworld --suite ML10 --out data/ML10`), else Gaussian. Reported:

  raw forward p50/p99 of each backend (numpy: observation clamp, high level + the chosen skill only;
  onnxruntime and torch: the whole graph), and `act()` p50/p99 (validation, the chosen backend, the output
  check) called in turn with the chosen backend's raw forward on each state: the goal is act within 10% of
  it; adaptation wall time (HI+LI at the bundle's default settings) for a 150-step and a
  500-step demonstration: the goal is under 1 s for 150 steps; and for the 150-step one with N demonstrations
  generated from it at new object and goal positions (settings.generate, N from --generate, default 8; the goal:
  under 2 s), and with N segments retrieved from a full retrieval index (settings.retrieve, N from --retrieve,
  default 16; deploy/retrieval.py: 10000 segments of real states, the search included; the goal: under 2 s), in
  turn with the plain one.

    python benchmarks/act_and_adapt.py [--calls 5000] [--generate 4 6 8] [--retrieve 8 16]

Last line: one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dmil_deploy.algo.config import make_config
from dmil_deploy.data.demos import Demo, Normalizer
from dmil_deploy.data.format import load_split
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import initialised_bundle, load_bundle
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.deploy.retrieval import MAX_SEGMENTS, SEGMENT_STEPS, build_index
from dmil_deploy.embodiments import SAWYER_METAWORLD
from dmil_deploy.settings import AdaptSettings

DATA = Path("data/ML10")


def real_demos() -> list[Demo] | None:
    if not (DATA / "fewshot").is_dir():
        return None
    return [d for demos in load_split(DATA, "fewshot").values() for d in demos]


def demo_of_length(demos: list[Demo] | None, length: int, rng: np.random.Generator) -> Demo:
    """A `length`-step demonstration: real demos laid end to end (or Gaussian states), cut to length."""
    if demos is None:
        return Demo(
            rng.standard_normal((length, 39)).astype(np.float32), rng.uniform(-1, 1, (length, 4)).astype(np.float32)
        )
    obs, act = [], []
    while sum(len(o) for o in obs) < length:
        d = demos[int(rng.integers(len(demos)))]
        obs.append(d.observations)
        act.append(d.actions)
    return Demo(np.concatenate(obs)[:length], np.concatenate(act)[:length])


def make_bundle(preset: str, norm: Normalizer, root: Path):
    return load_bundle(initialised_bundle(root / preset, make_config(preset), SAWYER_METAWORLD, norm))


def interleaved(fns: dict, states: np.ndarray, calls: int) -> dict[str, tuple[float, float]]:
    """p50/p99 (us) of each function, called in turn on the same state, so drift hits them all alike."""
    for s in states[:50]:
        for fn in fns.values():
            fn(s)
    times = {name: np.empty(calls) for name in fns}
    for i in range(calls):
        s = states[i % len(states)]
        for name, fn in fns.items():
            t = time.perf_counter()
            fn(s)
            times[name][i] = time.perf_counter() - t
    return {n: (float(np.percentile(t, 50) * 1e6), float(np.percentile(t, 99) * 1e6)) for n, t in times.items()}


def measure(
    preset: str, norm: Normalizer, demos, states, calls: int, root: Path, counts=(8,), retrieve=(16,)
) -> dict:
    bundle = make_bundle(preset, norm, root)
    policy = meta_trained_policy(bundle)
    out: dict = {"backend": policy.backend}
    cfg = make_config(preset)
    print(f"{preset} size: {cfg.depth}x{cfg.hidden}, K={cfg.num_skills}; backend chosen: {policy.backend}")
    names = ("numpy", "onnxruntime", "torch")
    for name in names:  # one at a time: torch's and onnxruntime's threads would slow whatever runs next
        p50, p99 = interleaved({name: policy.raw_forward(name)}, states, calls)[name]
        out[f"raw_{name}_p50_us"], out[f"raw_{name}_p99_us"] = p50, p99
        print(f"  raw {name:<12} p50 {p50:8.1f} us   p99 {p99:8.1f} us")
    out["fastest_backend_p50_us"] = min(out[f"raw_{n}_p50_us"] for n in names)
    pair = interleaved({"raw": policy.raw_forward(policy.backend), "act": policy.act}, states, calls)
    out["act_p50_us"], out["act_p99_us"] = pair["act"]
    out["act_over_raw"] = pair["act"][0] / pair["raw"][0]
    print(
        f"  act()            p50 {out['act_p50_us']:8.1f} us   p99 {out['act_p99_us']:8.1f} us   "
        f"({out['act_over_raw']:.2f}x its raw {policy.backend} forward, called in turn with it)"
    )
    out |= conditioned_act(preset, norm, demos, states, calls, root, policy)
    rng = np.random.default_rng(0)
    defaults = bundle.spec["adaptation"]
    if retrieve:
        out |= with_index(bundle, demos, rng)
    for length in (150, 500):
        demo = demo_of_length(demos, length, rng)
        adapt(bundle, [demo])  # warm-up
        generated = {f"_generate{n}": AdaptSettings(generate=n) for n in counts} if length == 150 else {}
        retrieved = {f"_retrieve{n}": AdaptSettings(retrieve=n) for n in retrieve} if length == 150 else {}
        settings = {"": AdaptSettings(), **generated, **retrieved}
        walls: dict[str, list[float]] = {name: [] for name in settings}
        for _ in range(3):  # in turn: drift hits both alike
            for name, chosen in settings.items():
                start = time.perf_counter()  # the whole call: generation happens inside it
                adapt(bundle, [demo], chosen)
                walls[name].append(time.perf_counter() - start)
        for name, times in walls.items():
            out[f"adapt_{length}{name}_s"] = statistics.median(times)
            print(
                f"  adapt {length}-step demo{added(name)}: "
                f"{out[f'adapt_{length}{name}_s']:.3f} s"
                f"  ({defaults['steps']} HI+LI steps, lr {defaults['lr']}, median of 3)"
            )
    return out


def added(name: str) -> str:
    """What a timing's name says the batch was given beside the demonstration ("_generate8": " + 8 generated")."""
    for prefix, what in (("_generate", "generated"), ("_retrieve", "retrieved")):
        if name.startswith(prefix):
            return f" + {name.removeprefix(prefix)} {what}"
    return ""


def with_index(bundle, demos, rng: np.random.Generator) -> dict:
    """The bundle given a full retrieval index (MAX_SEGMENTS segments of real states, what `dmil export
    --retrieval-index` keeps of a larger dataset), as a loaded one keys it; its file's size."""
    pool = [demo_of_length(demos, 5 * SEGMENT_STEPS, rng) for _ in range(MAX_SEGMENTS // 5)]
    index = build_index(pool, MAX_SEGMENTS)
    bundle.retrieval = index.keyed(bundle.normalizer)
    size = len(index.to_bytes())
    print(f"  retrieval index: {len(index)} segments of {SEGMENT_STEPS} steps, {size / 1e6:.1f} MB")
    return {"retrieval_index_mb": size / 1e6}


def conditioned_act(preset: str, norm: Normalizer, demos, states, calls: int, root: Path, plain) -> dict:
    """act() of a hierarchy conditioned on the state 10 steps ahead (dmil train --future-horizon 10), adapted on a
    500-step demonstration whose states it looks the condition up in at every step, in turn with the plain one's
    act(): the goal is under 1 ms."""
    cfg = make_config(preset, future_horizon=10)
    bundle = load_bundle(initialised_bundle(root / f"{preset}-future", cfg, SAWYER_METAWORLD, norm))
    demo = demo_of_length(demos, 500, np.random.default_rng(1))
    policy = adapt(bundle, [demo], AdaptSettings(steps=1), backend=plain.backend)
    pair = interleaved({"plain": plain.act, "conditioned": policy.act}, states, calls)
    out = {"act_conditioned_p50_us": pair["conditioned"][0], "act_conditioned_p99_us": pair["conditioned"][1]}
    print(
        f"  act() conditioned on a 500-step demonstration (H=10, a window of {policy.lookup.window}): p50 "
        f"{pair['conditioned'][0]:8.1f} us   p99 {pair['conditioned'][1]:8.1f} us   (plain, in turn: p50 "
        f"{pair['plain'][0]:.1f} us; {pair['conditioned'][0] / pair['plain'][0]:.2f}x)"
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=5000, help="act calls per measurement (default: 5000)")
    parser.add_argument("--generate", type=int, nargs="+", default=[8], metavar="N",
                        help="counts of generated demonstrations to time adaptation with (default: 8)")  # fmt: skip
    parser.add_argument("--retrieve", type=int, nargs="+", default=[16], metavar="N",
                        help="counts of retrieved segments to time adaptation with (default: 16)")  # fmt: skip
    args = parser.parse_args()
    demos = real_demos()
    rng = np.random.default_rng(0)
    if demos is None:
        print("data/ML10 not found: Gaussian observations and actions")
        states = rng.standard_normal((2000, 39)).astype(np.float32)
        norm = Normalizer(
            np.zeros(39, np.float32), np.ones(39, np.float32), np.zeros(4, np.float32), np.ones(4, np.float32)
        )
    else:
        states = np.concatenate([d.observations for d in demos])[:20000]
        norm = Normalizer.fit(demos)
        print(f"real Meta-world states from {DATA}/fewshot ({len(states)} states)")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads for adaptation")
    with tempfile.TemporaryDirectory() as tmp:
        cpu = measure("cpu", norm, demos, states, args.calls, Path(tmp), args.generate, args.retrieve)
        paper = measure("paper", norm, demos, states, args.calls, Path(tmp), retrieve=())
    result = {
        "act_p50_us": cpu["act_p50_us"],
        "act_p99_us": cpu["act_p99_us"],
        "fastest_backend_p50_us": cpu["fastest_backend_p50_us"],
        "backend": cpu["backend"],
        "adapt_150_s": cpu["adapt_150_s"],
        "adapt_500_s": cpu["adapt_500_s"],
        **{f"adapt_150_generate{n}_s": cpu[f"adapt_150_generate{n}_s"] for n in args.generate},
        **{f"adapt_150_retrieve{n}_s": cpu[f"adapt_150_retrieve{n}_s"] for n in args.retrieve},
        "retrieval_index_mb": cpu["retrieval_index_mb"],
        "act_over_fastest": cpu["act_p50_us"] / cpu["fastest_backend_p50_us"],
        "act_over_raw": cpu["act_over_raw"],
        "act_conditioned_p50_us": cpu["act_conditioned_p50_us"],
        "act_conditioned_p99_us": cpu["act_conditioned_p99_us"],
        "paper": {
            k: paper[k]
            for k in ("act_p50_us", "act_p99_us", "fastest_backend_p50_us", "backend", "adapt_150_s", "adapt_500_s")
        },
        "cpu_raw": {k: v for k, v in cpu.items() if k.startswith("raw_")},
        "paper_raw": {k: v for k, v in paper.items() if k.startswith("raw_")},
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
