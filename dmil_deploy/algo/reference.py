"""A plain reference of one DMIL meta-gradient, written straight from the paper's equations.

It computes what the authors' code computes, the way it computes it: separate MLPs for the high level and for
each skill (lists of raw weight tensors), a Python loop over tasks and over skills, labels and assignments under
`no_grad`, every skill evaluated on every state and masked in LI and LO, second-order through
`autograd.grad(..., create_graph=True)`. It is deliberately naive. The tests compare the library's meta-gradient
with it (float64, tight tolerance) and `benchmarks/meta_step.py` times the library against it.
"""

from __future__ import annotations

import torch

from dmil_deploy.algo.batch import Batch, TaskBatches
from dmil_deploy.algo.config import TrainConfig
from dmil_deploy.algo.networks import Hierarchy

Layers = list[tuple[torch.Tensor, torch.Tensor]]  # [(W [in, out], b [out]), ...]


def mlp(layers: Layers, x: torch.Tensor) -> torch.Tensor:
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = torch.relu(x)
    return x


def from_model(model: Hierarchy) -> tuple[Layers, list[Layers]]:
    """Copy the model's parameters into separate per-network layer lists (leaf tensors)."""
    lin = [m for m in model.high.net if isinstance(m, torch.nn.Linear)]
    high = [(m.weight.detach().T.clone().requires_grad_(), m.bias.detach().clone().requires_grad_()) for m in lin]
    bank = model.skills
    skills = [
        [
            (w[k].detach().clone().requires_grad_(), b[k, 0].detach().clone().requires_grad_())
            for w, b in zip(bank.weights, bank.biases, strict=True)
        ]
        for k in range(bank.num_skills)
    ]
    return high, skills


def to_model_layout(model: Hierarchy, g_high: Layers, g_skills: list[Layers]) -> dict[str, torch.Tensor]:
    """Gradients in the model's parameter names and shapes."""
    out = {}
    lin_names = [n for n, m in model.high.named_modules() if isinstance(m, torch.nn.Linear)]
    for name, (gw, gb) in zip(lin_names, g_high, strict=True):
        out[f"high.{name}.weight"], out[f"high.{name}.bias"] = gw.T, gb
    for i in range(len(g_skills[0])):
        out[f"skills.weights.{i}"] = torch.stack([g[i][0] for g in g_skills])
        out[f"skills.biases.{i}"] = torch.stack([g[i][1] for g in g_skills]).unsqueeze(1)
    return out


def _flat(batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return batch.flat_obs, batch.flat_act, batch.flat_mask


def _labels(skills: list[Layers], batch: Batch) -> torch.Tensor:
    s, a, _ = _flat(batch)
    with torch.no_grad():
        errs = torch.stack([((mlp(sk, s) - a) ** 2).mean(-1) for sk in skills])  # [K, N]
        return errs.argmin(0)


def _assign(high: Layers, batch: Batch) -> torch.Tensor:
    with torch.no_grad():
        return mlp(high, batch.flat_obs).argmax(-1)


def _high_loss(high: Layers, batch: Batch, labels: torch.Tensor, K: int, coef: float) -> torch.Tensor:
    s, _, m = _flat(batch)
    logp = torch.log_softmax(mlp(high, s), -1)
    ce = 0.0
    for k in range(K):
        ce = ce - ((labels == k).to(s.dtype) * logp[:, k] * m).sum()
    loss = ce / m.sum()
    if coef:
        p = logp.exp().reshape(*batch.mask.shape, K)
        pair = batch.mask[:, 1:] * batch.mask[:, :-1]
        same = sum(p[:, 1:, k] * p[:, :-1, k] for k in range(K))
        loss = loss + coef * ((1 - same) * pair).sum() / pair.sum()
    return loss


def _low_loss(skills: list[Layers], batch: Batch, assign: torch.Tensor) -> torch.Tensor:
    s, a, m = _flat(batch)
    total = 0.0
    for k, sk in enumerate(skills):
        w = (assign == k).to(s.dtype) * m
        if w.sum() > 0:
            total = total + (((mlp(sk, s) - a) ** 2).mean(-1) * w).sum() / w.sum()
    return total


def _sgd(params: list[torch.Tensor], loss, lr: float, second_order: bool) -> list[torch.Tensor]:
    if not torch.is_tensor(loss) or not loss.requires_grad:
        return params
    grads = torch.autograd.grad(loss, params, create_graph=second_order, allow_unused=True)
    return [p if g is None else p - lr * g for p, g in zip(params, grads, strict=True)]


def _unflat(flat: list[torch.Tensor]) -> Layers:
    return [(flat[i], flat[i + 1]) for i in range(0, len(flat), 2)]


def _flatten(layers: Layers) -> list[torch.Tensor]:
    return [t for wb in layers for t in wb]


def meta_gradient(
    high: Layers, skills: list[Layers], tasks: list[TaskBatches], cfg: TrainConfig
) -> tuple[Layers, list[Layers]]:
    """d/d theta of (1/m) sum_i [HO_i + LO_i] for hard-EM DMIL (both levels meta-learned)."""
    K, second = len(skills), not cfg.first_order
    theta = _flatten(high) + [t for sk in skills for t in _flatten(sk)]
    n_h, n_l = len(_flatten(high)), len(_flatten(skills[0]))
    total = [torch.zeros_like(t) for t in theta]
    for tb in tasks:
        lh, ll = _flatten(high), [_flatten(sk) for sk in skills]
        for _ in range(cfg.inner_steps):
            labels = _labels([_unflat(x) for x in ll], tb.tau1)  # HI
            lh = _sgd(lh, _high_loss(_unflat(lh), tb.tau1, labels, K, cfg.continuity), cfg.inner_lr, second)
            assign = _assign(_unflat(lh), tb.tau2)  # LI
            flat_ll = [t for x in ll for t in x]
            flat_ll = _sgd(flat_ll, _low_loss([_unflat(x) for x in ll], tb.tau2, assign), cfg.inner_lr, second)
            ll = [flat_ll[k * n_l : (k + 1) * n_l] for k in range(K)]
        ho = _high_loss(_unflat(lh), tb.tau3, _labels([_unflat(x) for x in ll], tb.tau3), K, cfg.continuity)
        lo = _low_loss([_unflat(x) for x in ll], tb.tau4, _assign(_unflat(lh), tb.tau4))
        grads = torch.autograd.grad((ho + lo) / len(tasks), theta, allow_unused=True)
        total = [t if g is None else t + g for t, g in zip(total, grads, strict=True)]
    g_high = _unflat(total[:n_h])
    g_skills = [_unflat(total[n_h + k * n_l : n_h + (k + 1) * n_l]) for k in range(K)]
    return g_high, g_skills
