"""Dual Meta Imitation Learning, the paper's Algorithm 1, top to bottom.

One meta-step, for every task i of a meta-batch (four batches tau1..tau4 of that task's demonstrations):

    HI  labels z_t = argmin_k ||pi_k(s_t) - a_t||^2 (sub-skills frozen); cross-entropy (+ continuity) on pi_h;
        lambda_h = theta_h - alpha * grad                                                     (tau1)
    LI  the adapted pi_{lambda_h} assigns each state to a skill; each skill k takes the MSE on its own
        states D_2k; lambda_k = theta_k - alpha * grad                                          (tau2)
        (HI then LI, repeated `inner_steps` times)
    HO  HI's loss with lambda_h, labels from the adapted skills -> meta-gradient for theta_h      (tau3)
    LO  LI's loss with lambda_k, assignment by lambda_h -> meta-gradient for theta_k              (tau4)

The meta-gradients of all tasks are averaged and applied to theta_h and all theta_k together, once per step (in a
distributed run each rank computes its shard's share of the mean, summed over the ranks: train/distributed.py).

Labels (HI, HO) and assignments (LI, LO) are discrete (hard EM) or detached probabilities (soft EM): the paper
freezes the other level in each step, so they carry no gradient and are computed outside the autograd graph.
Each sub-skill is evaluated only on the states assigned to it in LI and LO (a K-fold saving over masking).
Test-time adaptation (`adapt_params`) is the same inner loop, first-order, on the k demonstrations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dmil_deploy.algo.batch import Batch, TaskBatches
from dmil_deploy.algo.config import InnerLoop, LossConfig
from dmil_deploy.algo.networks import Hierarchy, Params, high_logits, skill_actions

__all__ = ["Batch", "LevelParams", "TaskBatches", "adapt_params", "inner_loop", "meta_gradients", "meta_step"]


@dataclass
class LevelParams:
    """Parameters of both levels: theta (meta) or lambda (adapted)."""

    high: Params
    skills: Params

    def flat(self) -> dict[str, torch.Tensor]:
        """Both levels as one dict, "high.<name>" and "skills.<name>", detached and contiguous: the layout of every
        weights file (a bundle's, a robot's version, an adaptation worker's reply)."""
        out = {f"high.{k}": v.detach().cpu().contiguous() for k, v in self.high.items()}
        return out | {f"skills.{k}": v.detach().cpu().contiguous() for k, v in self.skills.items()}

    @classmethod
    def from_flat(cls, tensors: dict[str, torch.Tensor]) -> LevelParams:
        """The inverse of `flat`."""
        level = lambda prefix: {n[len(prefix) :]: t for n, t in tensors.items() if n.startswith(prefix)}  # noqa: E731
        return cls(level("high."), level("skills."))


# --------------------------------------------------------------------------------------------------------------
# Labels and assignments: outside the graph (the other level is frozen in each step).


@torch.no_grad()
def skill_errors(model: Hierarchy, skills: Params, batch: Batch) -> torch.Tensor:
    """Per-step MSE of every sub-skill: [K, N]. All K skills in one batched call."""
    pred = skill_actions(model, skills, batch.flat_obs)  # [K, N, act]
    return (pred - batch.flat_act).pow(2).mean(-1)


@torch.no_grad()
def high_targets(model: Hierarchy, skills: Params, batch: Batch, losses: LossConfig) -> torch.Tensor:
    """Self-supervised classes for the high level, [N, K]: one-hot of the best skill (hard) or soft weights."""
    err = skill_errors(model, skills, batch)
    if losses.soft:
        return torch.softmax(-err.T / losses.soft_temperature, dim=-1)
    best = err.argmin(0)
    # One-hot by comparison (not F.one_hot), so the same code runs under vmap.
    return (best.unsqueeze(-1) == torch.arange(err.shape[0], device=err.device)).to(err.dtype)


@torch.no_grad()
def skill_assignment(model: Hierarchy, high: Params, batch: Batch, losses: LossConfig) -> torch.Tensor:
    """Which skill each state belongs to by the high level: [N, K] weights (one-hot for hard EM)."""
    logits = high_logits(model, high, batch.flat_obs)
    if losses.soft:
        return torch.softmax(logits, dim=-1)
    return (logits.argmax(-1, keepdim=True) == torch.arange(logits.shape[-1], device=logits.device)).to(logits.dtype)


# --------------------------------------------------------------------------------------------------------------
# The two losses.


def continuity_loss(probs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Expected skill-switch probability between consecutive states, 1 - sum_k p_t(k) p_{t+1}(k).

    A differentiable form of the paper's auxiliary loss sum_t [z_{t+1} != z_t] / len(tau).
    probs [B, L, K], mask [B, L].
    """
    pair = mask[:, 1:] * mask[:, :-1]
    switch = 1.0 - (probs[:, 1:] * probs[:, :-1]).sum(-1)
    return (switch * pair).sum() / pair.sum().clamp_min(1.0)


def high_loss(model: Hierarchy, high: Params, batch: Batch, targets: torch.Tensor, continuity: float) -> torch.Tensor:
    """L_h: cross-entropy of pi_h against the skill labels (eq. losshighadapt), plus the continuity term."""
    logits = high_logits(model, high, batch.flat_obs)
    mask = batch.flat_mask
    ce = -(targets * F.log_softmax(logits, dim=-1)).sum(-1)
    loss = (ce * mask).sum() / mask.sum().clamp_min(1.0)
    if continuity:
        probs = torch.softmax(logits, dim=-1).reshape(*batch.mask.shape, -1)
        loss = loss + continuity * continuity_loss(probs, batch.mask)
    return loss


def low_loss(model: Hierarchy, skills: Params, batch: Batch, assignment: torch.Tensor, soft: bool) -> torch.Tensor:
    """L_BC: sum over skills k of the MSE of skill k on its own states D_k (eq. losslowadapt, mean over N_k)."""
    obs, act, mask = batch.flat_obs, batch.flat_act, batch.flat_mask
    weights = assignment * mask.unsqueeze(-1)  # [N, K]
    if soft:  # every skill on every state, weighted by the (detached) assignment probabilities
        err = (skill_actions(model, skills, obs) - act).pow(2).mean(-1)  # [K, N]
        return ((err * weights.T).sum(-1) / weights.sum(0).clamp_min(1e-8)).sum()
    # Sort the real states by skill once; each skill then runs on its own contiguous block.
    skill = weights.argmax(-1)
    order = torch.argsort(skill[mask > 0], stable=True)
    valid = (mask > 0).nonzero().squeeze(-1)[order]
    counts = torch.bincount(skill[valid], minlength=weights.shape[-1])
    pred = skill_actions(model, skills, obs.index_select(0, valid), counts=counts.tolist())
    err = (pred - act.index_select(0, valid)).pow(2).mean(-1)
    # mean over each skill's own N_k states, summed over skills (a skill with no states adds nothing); a state
    # weighs its mask's value (1; less for a retrieved one), so N_k is the sum of the weights
    w = mask.index_select(0, valid).to(err.dtype)
    total = torch.bincount(skill[valid], weights=w, minlength=weights.shape[-1]).to(err.dtype)
    per_state = w / total.clamp_min(1e-8)[skill[valid]]  # 1 / N_k exactly when every weight is 1
    return (err * per_state).sum()


# --------------------------------------------------------------------------------------------------------------
# The four steps.


def sgd_update(params: Params, loss: torch.Tensor, inner: InnerLoop) -> Params:
    """lambda = theta - lr * grad."""
    if not loss.requires_grad:
        return params
    grads = torch.autograd.grad(loss, tuple(params.values()), create_graph=inner.create_graph, allow_unused=True)
    if inner.max_norm is not None:
        grads = clip_grads(grads, inner.max_norm)
    new = {n: p if g is None else p - inner.lr * g for (n, p), g in zip(params.items(), grads, strict=True)}
    if not inner.track:
        new = {n: p.detach().requires_grad_(True) for n, p in new.items()}
    return new


def clip_grads(grads: tuple[torch.Tensor | None, ...], max_norm: float) -> tuple[torch.Tensor | None, ...]:
    norm = torch.sqrt(sum(g.detach().double().pow(2).sum() for g in grads if g is not None))
    if not norm > max_norm:  # also a NaN norm: the result check after adaptation refuses it
        return grads
    scale = max_norm / float(norm)
    return tuple(None if g is None else g * scale for g in grads)


def hi_step(model: Hierarchy, params: LevelParams, tau1: Batch, losses: LossConfig, inner: InnerLoop) -> Params:
    """HI: label tau1 with the (frozen) sub-skills, take one SGD step of L_h on the high level."""
    targets = high_targets(model, params.skills, tau1, losses)
    loss = high_loss(model, params.high, tau1, targets, losses.continuity)
    return sgd_update(params.high, loss, inner)


def li_step(model: Hierarchy, params: LevelParams, tau2: Batch, losses: LossConfig, inner: InnerLoop) -> Params:
    """LI: the (frozen, adapted) high level splits tau2 into D_2k; one SGD step of L_BC on every sub-skill."""
    assignment = skill_assignment(model, params.high, tau2, losses)
    loss = low_loss(model, params.skills, tau2, assignment, losses.soft)
    return sgd_update(params.skills, loss, inner)


def inner_loop(
    model: Hierarchy, theta: LevelParams, tau1: Batch, tau2: Batch, losses: LossConfig, inner: InnerLoop
) -> LevelParams:
    """HI then LI, `inner.steps` times. A level that is not adapted keeps theta (DMIL-High / DMIL-Low)."""
    lam = LevelParams(theta.high, theta.skills)
    for _ in range(inner.steps):
        if inner.adapt_high:
            lam = LevelParams(hi_step(model, lam, tau1, losses, inner), lam.skills)
        if inner.adapt_low:
            lam = LevelParams(lam.high, li_step(model, lam, tau2, losses, inner))
    return lam


def ho_loss(model: Hierarchy, lam: LevelParams, tau3: Batch, losses: LossConfig) -> torch.Tensor:
    """HO: L_h(lambda_h, tau3), labels from the adapted skills; its gradient w.r.t. theta_h is the meta-gradient."""
    targets = high_targets(model, lam.skills, tau3, losses)
    return high_loss(model, lam.high, tau3, targets, losses.continuity)


def lo_loss(model: Hierarchy, lam: LevelParams, tau4: Batch, losses: LossConfig) -> torch.Tensor:
    """LO: L_BC(lambda_k, D_4k), assignment by lambda_h; its gradient w.r.t. theta_k is the meta-gradient."""
    assignment = skill_assignment(model, lam.high, tau4, losses)
    return low_loss(model, lam.skills, tau4, assignment, losses.soft)


def task_meta_loss(
    model: Hierarchy, theta: LevelParams, tb: TaskBatches, losses: LossConfig, inner: InnerLoop
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inner loop on tau1/tau2, then the outer losses (HO, LO) of one task."""
    lam = inner_loop(model, theta, tb.tau1, tb.tau2, losses, inner)
    return ho_loss(model, lam, tb.tau3, losses), lo_loss(model, lam, tb.tau4, losses)


def meta_gradients(
    model: Hierarchy,
    tasks: list[TaskBatches],
    losses: LossConfig,
    inner: InnerLoop,
    num_tasks: int | None = None,
) -> dict[str, float]:
    """Accumulate the mean meta-gradient of all tasks into the parameters' .grad; return loss statistics.

    `num_tasks` is the size of the meta-batch the mean is over (default: len(tasks)). A rank of a distributed run
    passes its shard and the whole meta-batch's size: its gradients and statistics are then its share of the
    mean, and their sum over the ranks is the mean."""
    num_tasks = num_tasks or len(tasks)
    theta = LevelParams(*model.split_params())
    ho_sum = lo_sum = 0.0
    for tb in tasks:
        ho, lo = task_meta_loss(model, theta, tb, losses, inner)
        loss = (ho + lo) / num_tasks
        if loss.requires_grad:  # backward per task frees that task's graph before the next one
            loss.backward()
        ho_sum += float(ho.detach())
        lo_sum += float(lo.detach())
    return {"ho_loss": ho_sum / num_tasks, "lo_loss": lo_sum / num_tasks}


Reduce = Callable[[Hierarchy, dict[str, float]], dict[str, float]]


def meta_step(
    model: Hierarchy,
    optimizer: torch.optim.Optimizer,
    tasks: list[TaskBatches],
    losses: LossConfig,
    inner: InnerLoop,
    num_tasks: int | None = None,
    reduce: Reduce | None = None,
) -> dict[str, float]:
    """One iteration of Algorithm 1: both levels updated together, once. A distributed run passes a rank's shard,
    the meta-batch's size and `reduce`, which sums the gradients and statistics over the ranks before the
    optimiser step (anything applied to the gradients, such as clipping, belongs after it)."""
    optimizer.zero_grad(set_to_none=True)
    stats = meta_gradients(model, tasks, losses, inner, num_tasks)
    if reduce is not None:
        stats = reduce(model, stats)
    optimizer.step()
    return stats


# --------------------------------------------------------------------------------------------------------------
# Few-shot adaptation at test time: the same inner loop, first-order, on the k demonstrations.


def adapt_params(
    model: Hierarchy,
    demos: Batch,
    losses: LossConfig,
    steps: int,
    lr: float,
    adapt_high: bool,
    adapt_low: bool,
    max_norm: float | None = None,
) -> LevelParams:
    """HI then LI on the demonstrations (tau1 = tau2 = the demos), `steps` times, on the levels given. Returns
    detached lambda. `max_norm` bounds each step's gradient norm (a safeguard for unusual demonstrations, not
    reached on ordinary ones)."""
    theta = LevelParams(
        {n: p.detach().clone().requires_grad_(True) for n, p in model.high.named_parameters()},
        {n: p.detach().clone().requires_grad_(True) for n, p in model.skills.named_parameters()},
    )
    inner = InnerLoop(steps, lr, adapt_high, adapt_low, create_graph=False, track=False, max_norm=max_norm)
    lam = inner_loop(model, theta, demos, demos, losses, inner)
    return LevelParams({n: p.detach() for n, p in lam.high.items()}, {n: p.detach() for n, p in lam.skills.items()})


@torch.no_grad()
def hierarchy_actions(model: Hierarchy, params: LevelParams, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """z = argmax pi_h(s), a = pi_z(s) with given parameters: (actions [N, act], skills [N])."""
    skill = high_logits(model, params.high, obs).argmax(-1)
    all_actions = skill_actions(model, params.skills, obs)  # [K, N, act]
    action = all_actions.gather(0, skill.view(1, -1, 1).expand(1, -1, all_actions.shape[-1])).squeeze(0)
    return action, skill


@torch.no_grad()
def switch_rate(model: Hierarchy, high: Params, batch: Batch) -> float:
    """Fraction of consecutive real steps where argmax pi_h changes skill."""
    z = high_logits(model, high, batch.flat_obs).argmax(-1).reshape(batch.mask.shape)
    pair = batch.mask[:, 1:] * batch.mask[:, :-1]
    return float(((z[:, 1:] != z[:, :-1]).to(pair.dtype) * pair).sum() / pair.sum().clamp_min(1.0))
