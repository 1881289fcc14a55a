"""Networks of the DMIL hierarchy: a high-level classifier over K sub-skills and a bank of K sub-skills.

The K sub-skills are ONE module with stacked weights ([K, in, out] per layer), so every skill runs in one
batched matmul (`torch.baddbmm`). No BatchNorm anywhere: its running statistics break `vmap` and leak
information across tasks.
"""

from __future__ import annotations

import math
from itertools import pairwise

import torch
from torch import nn
from torch.func import functional_call

Params = dict[str, torch.Tensor]


def _layer_sizes(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> list[tuple[int, int]]:
    sizes = [in_dim, *hidden, out_dim]
    return list(pairwise(sizes))


class HighLevel(nn.Module):
    """pi_h(s) -> logits over K sub-skills (a classifier on states only)."""

    def __init__(self, obs_dim: int, num_skills: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, (n_in, n_out) in enumerate(_layer_sizes(obs_dim, hidden, num_skills)):
            if i:
                layers.append(nn.ReLU())
            layers.append(nn.Linear(n_in, n_out))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class SkillBank(nn.Module):
    """K sub-skill MLPs pi_k(s) -> a with stacked weights.

    `forward(obs)` runs every skill on every state: [N, obs] -> [K, N, act].
    `forward(obs, counts=[n_0, .., n_K-1])` runs each skill on its own states, `obs` sorted by skill (the first n_0
    rows are skill 0's, ...): [N, obs] -> [N, act]. Used in LI and LO: no state is run through a skill it is not
    assigned to.
    """

    def __init__(self, obs_dim: int, act_dim: int, num_skills: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.num_skills = num_skills
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for n_in, n_out in _layer_sizes(obs_dim, hidden, act_dim):
            # Same initialisation as nn.Linear, drawn independently for each skill.
            bound = 1.0 / math.sqrt(n_in)
            self.weights.append(nn.Parameter(torch.empty(num_skills, n_in, n_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(num_skills, 1, n_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, counts: list[int] | None = None) -> torch.Tensor:
        last = len(self.weights) - 1
        if counts is not None:
            # unbind once per layer: its backward stacks the K gradients instead of zero-filling K full tensors.
            layers = [(w.unbind(0), b.unbind(0)) for w, b in zip(self.weights, self.biases, strict=True)]
            outs = []
            for k, h in enumerate(obs.split(counts)):
                if not counts[k]:
                    continue
                for i, (ws, bs) in enumerate(layers):
                    h = torch.addmm(bs[k], h, ws[k])
                    h = h if i == last else torch.relu(h)
                outs.append(h)
            return torch.cat(outs)
        h = obs.expand(self.num_skills, *obs.shape)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            h = h if i == last else torch.relu(h)
        return h


class Hierarchy(nn.Module):
    """The two-level policy. Acts on normalised observations and outputs normalised actions."""

    def __init__(
        self, obs_dim: int, act_dim: int, num_skills: int, high_hidden: tuple[int, ...], skill_hidden: tuple[int, ...]
    ) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.num_skills = obs_dim, act_dim, num_skills
        self.high = HighLevel(obs_dim, num_skills, high_hidden)
        self.skills = SkillBank(obs_dim, act_dim, num_skills, skill_hidden)

    def split_params(self) -> tuple[Params, Params]:
        """The meta-parameters (theta_h, theta_l) as two dicts of the module's own tensors."""
        return dict(self.high.named_parameters()), dict(self.skills.named_parameters())

    def load_split_params(self, high: Params, skills: Params) -> None:
        with torch.no_grad():
            for name, p in self.high.named_parameters():
                p.copy_(high[name])
            for name, p in self.skills.named_parameters():
                p.copy_(skills[name])


def high_logits(model: Hierarchy, params: Params, obs: torch.Tensor) -> torch.Tensor:
    return functional_call(model.high, params, (obs,))


def skill_actions(model: Hierarchy, params: Params, obs: torch.Tensor, counts: list[int] | None = None) -> torch.Tensor:
    return functional_call(model.skills, params, (obs,), {"counts": counts})
