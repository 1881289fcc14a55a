"""After meta-training on the synthetic family, one-shot adaptation works on held-out tasks.

Thresholds, chosen with margin from seeds 0-2 (600 meta-steps, the `synthetic` preset): the adapted query-set
BC loss was 4-9% of the unadapted one (we require < 25%), the mean segmentation agreement 0.92-0.98 (we require
>= 0.85) and the worst task's 0.71-0.97 (we require >= 0.6).
"""

import dataclasses

import numpy as np
import pytest
import torch

from dmil_deploy.envs import synthetic
from dmil_deploy.eval import synthetic as synthetic_eval
from dmil_deploy.train.trainer import Trainer


@pytest.fixture(scope="module")
def trained():
    cfg = synthetic.synthetic_config(steps=600, seed=0)
    data = synthetic.make_dataset(synthetic.train_tasks(), 30, seed=0)
    trainer = Trainer(cfg, data, progress=False)
    model = trainer.train()
    return model, trainer.norm, cfg


@pytest.mark.outcome
def test_one_shot_adaptation_on_held_out_tasks(trained) -> None:
    model, norm, cfg = trained
    results = synthetic_eval.evaluate_few_shot(model, norm, cfg, synthetic.test_tasks(), shots=1, queries=5, seed=100)
    before = np.mean([r.loss_before for r in results])
    after = np.mean([r.loss_after for r in results])
    agreement = [r.agreement for r in results]
    assert after < 0.25 * before, (before, after)
    assert np.mean(agreement) >= 0.85, agreement
    assert min(agreement) >= 0.6, agreement


def test_held_out_tasks_are_really_new() -> None:
    train = {(t.first, t.second, t.threshold) for t in synthetic.train_tasks()}
    test = {(t.first, t.second, t.threshold) for t in synthetic.test_tasks()}
    assert not train & test
    assert {(f, s) for f, s, _ in test} - {(f, s) for f, s, _ in train}, "no held-out ordering"


def test_segmentation_agreement_is_relabelling_invariant() -> None:
    true = np.array([0, 0, 1, 1, 2])
    assert synthetic_eval.segmentation_agreement(np.array([2, 2, 0, 0, 1]), true, 3) == 1.0
    assert synthetic_eval.segmentation_agreement(np.array([0, 0, 0, 0, 0]), true, 3) == pytest.approx(0.4)


@pytest.mark.outcome
def test_continuity_loss_lowers_switch_rate() -> None:
    """K=5 (more than the 3 true skills) and noisy demonstrations, so the high level can flicker between skills.

    One hierarchy meta-trained with the continuity loss (coefficient 1, the paper's appendix text), adapted on one
    demonstration of each held-out task with the loss off and on (100 HI+LI steps). Seeds 0, 1, 3, 4 measured
    0.072 / 0.064 / 0.074 / 0.058 switches per step off and 0.039 / 0.044 / 0.052 / 0.040 on (true rate:
    1/29 = 0.034). We require a 15% reduction.
    """
    cfg = synthetic.synthetic_config(steps=300, seed=0, num_skills=5, continuity=1.0)
    data = synthetic.make_dataset(synthetic.train_tasks(), 30, seed=0, noise=0.03)
    trainer = Trainer(cfg, data, progress=False)
    model = trainer.train()
    rates = {}
    for coef in (0.0, 1.0):
        adapt_cfg = dataclasses.replace(cfg, continuity=coef, adapt=dataclasses.replace(cfg.adapt, steps=100))
        results = synthetic_eval.evaluate_few_shot(model, trainer.norm, adapt_cfg, synthetic.test_tasks(), noise=0.03)
        rates[coef] = float(np.mean([r.switch_rate for r in results]))
    assert rates[1.0] < 0.85 * rates[0.0], rates


def test_continuity_loss_changes_the_meta_gradient() -> None:
    """The continuity term is differentiable: it changes theta_h's meta-gradient. Without an inner loop (em) it is
    a function of the high level alone, so there the sub-skills' gradient stays exactly as it was."""
    from dmil_deploy.algo.dmil import meta_gradients
    from dmil_deploy.algo.networks import Hierarchy
    from dmil_deploy.data.demos import Normalizer, TaskSampler

    data = synthetic.make_dataset(synthetic.train_tasks()[:4], 4, seed=0)
    sampler = TaskSampler(data, Normalizer.fit([d for ds in data.values() for d in ds]), seed=0)
    tasks = sampler.meta_batch(3, 2, 30)
    for variant in ("dmil", "em"):
        grads = {}
        for coef in (0.0, 1.0):
            torch.manual_seed(0)
            model = Hierarchy(2, 2, 3, (16,), (16,))
            inner = {} if variant == "em" else {"inner_steps": 1}  # em fixes it at 0
            cfg = synthetic.synthetic_config(variant=variant, continuity=coef, **inner)
            meta_gradients(model, tasks, cfg.losses, cfg.inner)
            grads[coef] = {n: p.grad.clone() for n, p in model.named_parameters()}
        high = [n for n in grads[0.0] if n.startswith("high")]
        assert any((grads[0.0][n] - grads[1.0][n]).abs().max() > 1e-6 for n in high), variant
        if variant == "em":
            for n in set(grads[0.0]) - set(high):
                torch.testing.assert_close(grads[0.0][n], grads[1.0][n], rtol=0, atol=0)
