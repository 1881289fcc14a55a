"""Every variant runs from the same code, and the level a variant does not meta-learn is never adapted."""

import numpy as np
import pytest
import torch

from dmil_deploy.algo.config import VARIANTS, TrainConfig
from dmil_deploy.algo.dmil import LevelParams, adapt_params, inner_loop, meta_step
from dmil_deploy.algo.networks import Hierarchy
from dmil_deploy.data.demos import Demo, Normalizer, TaskSampler, demos_to_batch
from dmil_deploy.envs import synthetic


def small(variant: str) -> TrainConfig:
    inner = {} if "inner_steps" in VARIANTS[variant].fixes else {"inner_steps": 2}  # bc and em fix it at 0
    return synthetic.synthetic_config(variant=variant, hidden=16, depth=1, tasks_per_step=2, **inner)


@pytest.fixture(scope="module")
def data():
    tasks = synthetic.make_dataset(synthetic.train_tasks()[:3], 4, seed=0)
    norm = Normalizer.fit([d for demos in tasks.values() for d in demos])
    return tasks, norm


def changed(before: dict, after: dict) -> bool:
    return any(not torch.equal(before[n], after[n]) for n in before)


@pytest.mark.outcome
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_trains_and_adapts(variant: str, data) -> None:
    tasks, norm = data
    cfg = small(variant)
    torch.manual_seed(0)
    model = Hierarchy(2, 2, cfg.num_skills, cfg.hidden_sizes, cfg.hidden_sizes)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    sampler = TaskSampler(tasks, norm, seed=0)
    batch = sampler.meta_batch(cfg.tasks_per_step, cfg.trajs_per_batch, cfg.window)
    stats = meta_step(model, torch.optim.Adam(model.parameters(), lr=1e-2), batch, cfg.losses, cfg.inner)
    assert all(torch.isfinite(torch.tensor(v)) for v in stats.values())
    after = {n: p.detach() for n, p in model.named_parameters()}
    assert changed({n: v for n, v in before.items() if n.startswith("skills")}, after), "sub-skills not trained"
    if cfg.num_skills > 1:
        assert changed({n: v for n, v in before.items() if n.startswith("high")}, after), "high level not trained"

    theta = LevelParams(*model.split_params())
    # Inner loop of meta-training.
    tb = batch[0]
    lam = inner_loop(model, theta, tb.tau1, tb.tau2, cfg.losses, cfg.inner)
    assert changed(theta.high, lam.high) == (cfg.is_meta and cfg.meta_high)
    assert changed(theta.skills, lam.skills) == (cfg.is_meta and cfg.meta_low)
    # Test-time adaptation.
    demo = demos_to_batch([tasks[sampler.names[0]][0]], norm)
    adapted = adapt_params(model, demo, cfg.losses, 3, 0.1, cfg.adapt_high, cfg.adapt_low)
    assert changed(theta.high, adapted.high) == cfg.adapt_high
    assert changed(theta.skills, adapted.skills) == cfg.adapt_low


def test_variant_levels() -> None:
    """The paper's appendix: DMIL-High adapts only the high level, DMIL-Low only the sub-skills."""
    assert (small("dmil-high").adapt_high, small("dmil-high").adapt_low) == (True, False)
    assert (small("dmil-low").adapt_high, small("dmil-low").adapt_low) == (False, True)
    assert (small("dmil").adapt_high, small("dmil").adapt_low) == (True, True)
    assert small("maml-bc").num_skills == 1 and small("bc").num_skills == 1 and small("bc").inner_steps == 0
    assert small("em").num_skills == 3 and small("em").inner_steps == 0
    # a value given explicitly that contradicts the variant raises, naming both (it used to be rewritten)
    with pytest.raises(ValueError, match=r"variant 'bc' fixes num_skills=1, but num_skills=3 was given"):
        TrainConfig(variant="bc", num_skills=3)
    with pytest.raises(ValueError, match=r"variant 'em' fixes inner_steps=0, but inner_steps=2 was given"):
        synthetic.synthetic_config(variant="em", inner_steps=2)
    assert TrainConfig(variant="bc", num_skills=1).num_skills == 1  # agreeing with the variant is fine
    assert (small("em").adapt_high, small("em").adapt_low) == (True, True)  # fine-tuned at test time


def test_unknown_variant_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown variant 'dmill'"):
        TrainConfig(variant="dmill")


def test_the_inner_loop_can_draw_from_k_demonstrations_and_the_outer_from_the_others() -> None:
    """inner_demos=k: tau1 and tau2 come from the same k demonstrations of a task, tau3 and tau4 from its others
    (each demonstration below is constant at its own index, so a window tells which one it came from); 0 keeps the
    default draw, exactly."""
    tasks = {f"t{t}": [Demo(np.full((12, 2), i, np.float32), np.zeros((12, 2), np.float32)) for i in range(5)]
             for t in range(3)}  # fmt: skip
    norm = Normalizer(np.zeros(2, np.float32), np.ones(2, np.float32), np.zeros(2, np.float32), np.ones(2, np.float32))
    for k in (1, 3):
        for batch in TaskSampler(tasks, norm, seed=4).meta_batch(6, 8, 5, inner_demos=k):
            taus = (batch.tau1, batch.tau2, batch.tau3, batch.tau4)
            source = [set(b.obs[b.mask.bool()][:, 0].round().int().tolist()) for b in taus]
            inner, outer = source[0] | source[1], source[2] | source[3]
            assert len(inner) <= k and not inner & outer, (k, source)
    default, explicit = (TaskSampler(tasks, norm, seed=4).meta_batch(6, 8, 5, **kw) for kw in ({}, {"inner_demos": 0}))
    for x, y in zip(default, explicit, strict=True):
        assert all(torch.equal(getattr(x, t).obs, getattr(y, t).obs) for t in ("tau1", "tau2", "tau3", "tau4"))
    with pytest.raises(ValueError, match="needs at least 6"):
        TaskSampler(tasks, norm, seed=4).meta_batch(2, 8, 5, inner_demos=5)
