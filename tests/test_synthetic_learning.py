"""After meta-training on the synthetic family, one-shot adaptation works on held-out tasks.

Thresholds, chosen with margin from seeds 0-2 (600 meta-steps, the `synthetic` preset): the adapted query-set
BC loss was 4-9% of the unadapted one (we require < 25%), the mean segmentation agreement 0.92-0.98 (we require
>= 0.85) and the worst task's 0.71-0.97 (we require >= 0.6).
"""

import numpy as np
import pytest
import torch

from dmil_deploy.envs import synthetic
from dmil_deploy.training import Trainer


@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(2)
    cfg = synthetic.synthetic_config(steps=600, seed=0)
    data = synthetic.make_dataset(synthetic.train_tasks(), 30, seed=0)
    trainer = Trainer(cfg, data, progress=False)
    return trainer.train(), trainer.norm, cfg


def test_one_shot_adaptation_on_held_out_tasks(trained) -> None:
    model, norm, cfg = trained
    results = synthetic.evaluate_few_shot(model, norm, cfg, synthetic.test_tasks(), shots=1, queries=5, seed=100)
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
    assert synthetic.segmentation_agreement(np.array([2, 2, 0, 0, 1]), true, 3) == 1.0
    assert synthetic.segmentation_agreement(np.array([0, 0, 0, 0, 0]), true, 3) == pytest.approx(0.4)


def _adapted_switch_rate(continuity: float, seed: int) -> float:
    """Meta-train with the given continuity coefficient (K=5 > the 3 true skills, noisy demonstrations, so
    skills can flicker), adapt on one demo of each held-out task, and measure switches along query trajectories."""
    cfg = synthetic.synthetic_config(steps=300, seed=seed, num_skills=5, continuity=continuity)
    data = synthetic.make_dataset(synthetic.train_tasks(), 30, seed=seed, noise=0.03)
    trainer = Trainer(cfg, data, progress=False)
    model = trainer.train()
    results = synthetic.evaluate_few_shot(model, trainer.norm, cfg, synthetic.test_tasks(), noise=0.03)
    return float(np.mean([r.switch_rate for r in results]))


def test_continuity_loss_lowers_switch_rate() -> None:
    """Seeds 0 and 1 measured 0.058 / 0.051 switches per step without the loss and 0.028 / 0.026 with it
    (coefficient 1, the paper's appendix text); the true rate is 1/29 = 0.034. We require a 25% reduction."""
    torch.set_num_threads(2)
    off, on = _adapted_switch_rate(0.0, seed=0), _adapted_switch_rate(1.0, seed=0)
    assert on < 0.75 * off, (off, on)
