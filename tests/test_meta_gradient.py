"""The library's meta-gradient equals a plain per-task reference written from the paper's equations."""

import pytest
import torch

from dmil_deploy.algo import reference
from dmil_deploy.algo.batch import Batch, TaskBatches
from dmil_deploy.algo.config import TrainConfig
from dmil_deploy.algo.dmil import meta_gradients, skill_assignment
from dmil_deploy.algo.networks import Hierarchy


def random_batch(gen: torch.Generator, b: int, length: int, obs_dim: int, act_dim: int) -> Batch:
    obs = torch.randn(b, length, obs_dim, generator=gen, dtype=torch.float64)
    act = torch.randn(b, length, act_dim, generator=gen, dtype=torch.float64)
    mask = torch.ones(b, length, dtype=torch.float64)
    mask[0, length - 3 :] = 0.0  # padded tail: masked steps must not count
    return Batch(obs, act, mask)


def make_problem(seed: int, num_tasks: int = 3):
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = Hierarchy(5, 2, 3, (12, 12), (10, 10)).double()
    tasks = [TaskBatches(*(random_batch(gen, 3, 9, 5, 2) for _ in range(4))) for _ in range(num_tasks)]
    return model, tasks


@pytest.mark.parametrize("first_order", [False, True])
@pytest.mark.parametrize("inner_steps", [1, 2])
def test_meta_gradient_matches_reference(first_order: bool, inner_steps: int) -> None:
    cfg = TrainConfig(
        num_skills=3, inner_steps=inner_steps, inner_lr=0.3, continuity=0.5, first_order=first_order, tasks_per_step=3
    )
    model, tasks = make_problem(seed=3)
    # Uneven skill assignments, so the per-skill subsets (and their 1/N_k) really differ in size.
    counts = sum(
        skill_assignment(model, dict(model.high.named_parameters()), tb.tau4, cfg.losses).sum(0) for tb in tasks
    )
    assert len(set(counts.tolist())) > 1, counts

    meta_gradients(model, tasks, cfg.losses, cfg.inner)
    ours = {n: p.grad for n, p in model.named_parameters()}
    ref = reference.to_model_layout(model, *reference.meta_gradient(*reference.from_model(model), tasks, cfg))

    assert set(ours) == set(ref)
    for name in ours:
        torch.testing.assert_close(ours[name], ref[name], rtol=1e-9, atol=1e-11, msg=name)
    assert any(float(g.abs().max()) > 1e-4 for g in ours.values())


def test_second_order_differs_from_first_order() -> None:
    """The second-order terms are really there (otherwise the test above would not tell the two apart)."""
    grads = {}
    for first_order in (False, True):
        model, tasks = make_problem(seed=3)
        cfg = TrainConfig(inner_steps=1, inner_lr=0.3, first_order=first_order)
        meta_gradients(model, tasks, cfg.losses, cfg.inner)
        grads[first_order] = torch.cat([p.grad.flatten() for p in model.parameters()])
    assert (grads[False] - grads[True]).abs().max() > 1e-6
