"""The whole hierarchy as one inference graph: raw observation in; action, skill and skill probabilities out.

`InferenceHierarchy` first clamps the raw observation to the bundle's observation limits (the training range
widened by a margin, `Bundle.limits`), so the normalised input of every layer is bounded whatever finite
value a robot sends; inside the limits the clamp is the identity. It then folds the normalisation into the first
and last layers (so a forward pass is exactly the networks' matmuls), runs the high level, picks
`z = argmax p(z|s)`, runs every skill in one batched matmul, gathers skill z's action and clips it to the action
bounds. It is what `hierarchy.onnx` contains, and the torch backend of `HierarchyPolicy`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.data.demos import Normalizer


@dataclass(frozen=True)
class Limits:
    """What the serving graph clamps to (float32): observations to [obs_low, obs_high] before the first layer,
    actions to [act_low, act_high] after the last."""

    obs_low: np.ndarray
    obs_high: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray

    @classmethod
    def of(cls, obs_low, obs_high, act_low, act_high) -> Limits:
        return cls(*(np.ascontiguousarray(v, dtype=np.float32) for v in (obs_low, obs_high, act_low, act_high)))


def input_limits(limits: Limits, norm: Normalizer) -> Limits:
    """The limits of the graph's raw input: the observation's, then, for a hierarchy conditioned on a future state
    (data/future.py), the condition's: the observation limits of its dimensions."""
    if norm.condition is None:
        return limits
    c = norm.condition
    low, high = (np.concatenate([bound, bound[c]]) for bound in (limits.obs_low, limits.obs_high))
    return Limits.of(low, high, limits.act_low, limits.act_high)


def folded_layers(params: LevelParams, norm: Normalizer) -> tuple[list[tuple[np.ndarray, np.ndarray]], list]:
    """Float32 numpy layers with the normalisation folded in.

    high: [(W [in, out], b [out]), ...]; skills: [(W [K, in, out], b [K, out]), ...]. The raw observation enters the
    first layers directly; the skills' last layer outputs raw (de-normalised) actions.
    """
    affine, shift = norm.obs_affine()  # norm_obs(x) = affine @ x + shift
    inv_std = None if norm.features is not None else np.diag(affine)  # the observation alone: a diagonal

    def np64(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().double().numpy()

    n_high = len(params.high) // 2
    high = []
    for i in range(n_high):
        w, b = np64(params.high[f"net.{2 * i}.weight"]).T, np64(params.high[f"net.{2 * i}.bias"])
        if i == 0:
            w, b = (w * inv_std[:, None] if inv_std is not None else affine.T @ w), b + shift @ w
        high.append((w, b))
    n_skill = len(params.skills) // 2
    skills = []
    for i in range(n_skill):
        w, b = np64(params.skills[f"weights.{i}"]), np64(params.skills[f"biases.{i}"])[:, 0]
        if i == 0:
            folded = w * inv_std[None, :, None] if inv_std is not None else np.einsum("ij,kio->kjo", affine, w)
            w, b = folded, b + np.einsum("i,kio->ko", shift, w)
        if i == n_skill - 1:
            std, mean = norm.act_std.astype(np.float64), norm.act_mean.astype(np.float64)
            w, b = w * std, b * std + mean
        skills.append((w, b))
    as32 = lambda layers: [(w.astype(np.float32), b.astype(np.float32)) for w, b in layers]  # noqa: E731
    return as32(high), as32(skills)


class InferenceHierarchy(nn.Module):
    """obs [N, obs_dim] (raw; [observation, condition] for a conditioned hierarchy) -> action [N, act_dim] (raw,
    clipped), skill [N] (int64), probs [N, K]."""

    def __init__(self, params: LevelParams, norm: Normalizer, limits: Limits) -> None:
        super().__init__()
        high, skills = folded_layers(params, norm)
        self.high_w = nn.ParameterList([nn.Parameter(torch.from_numpy(w), requires_grad=False) for w, _ in high])
        self.high_b = nn.ParameterList([nn.Parameter(torch.from_numpy(b), requires_grad=False) for _, b in high])
        self.skill_w = nn.ParameterList([nn.Parameter(torch.from_numpy(w), requires_grad=False) for w, _ in skills])
        self.skill_b = nn.ParameterList(
            [nn.Parameter(torch.from_numpy(b[:, None, :]).contiguous(), requires_grad=False) for _, b in skills]
        )
        self.num_skills = int(skills[0][0].shape[0])
        limits = input_limits(limits, norm)
        self.register_buffer("obs_low", torch.as_tensor(limits.obs_low))
        self.register_buffer("obs_high", torch.as_tensor(limits.obs_high))
        self.register_buffer("low", torch.as_tensor(limits.act_low))
        self.register_buffer("high", torch.as_tensor(limits.act_high))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        obs = torch.clamp(obs, self.obs_low, self.obs_high)
        h = obs
        last = len(self.high_w) - 1
        for i, (w, b) in enumerate(zip(self.high_w, self.high_b, strict=True)):
            h = h @ w + b
            h = h if i == last else torch.relu(h)
        probs = torch.softmax(h, dim=-1)
        skill = torch.argmax(probs, dim=-1)
        k = self.num_skills
        a = obs.unsqueeze(0).expand(k, -1, -1)
        last = len(self.skill_w) - 1
        for i, (w, b) in enumerate(zip(self.skill_w, self.skill_b, strict=True)):
            a = torch.baddbmm(b, a, w)
            a = a if i == last else torch.relu(a)
        index = skill.view(1, -1, 1).expand(1, -1, a.shape[-1])
        action = torch.gather(a, 0, index).squeeze(0)
        return torch.clamp(action, self.low, self.high), skill, probs


def onnx_model(params: LevelParams, norm: Normalizer, limits: Limits):
    """The same computation as `InferenceHierarchy`, built directly as an ONNX graph from the folded weights
    (milliseconds, no tracing): observation [N, obs] -> action [N, act], skill [N] (int64), skill_probs [N, K]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    high, skills = folded_layers(params, norm)
    k, act_dim = skills[-1][0].shape[0], skills[-1][0].shape[2]
    limits = input_limits(limits, norm)
    inits, nodes = [], []

    def const(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def dense(x: str, w: np.ndarray, b: np.ndarray, tag: str, relu: bool) -> str:
        nodes.append(helper.make_node("MatMul", [x, const(f"{tag}_w", w)], [f"{tag}_mm"]))
        nodes.append(helper.make_node("Add", [f"{tag}_mm", const(f"{tag}_b", b)], [f"{tag}_z"]))
        if not relu:
            return f"{tag}_z"
        nodes.append(helper.make_node("Relu", [f"{tag}_z"], [f"{tag}_h"]))
        return f"{tag}_h"

    nodes.append(helper.make_node("Max", ["observation", const("obs_low", limits.obs_low)], ["obs_lo"]))
    nodes.append(helper.make_node("Min", ["obs_lo", const("obs_high", limits.obs_high)], ["obs"]))
    h = "obs"
    for i, (w, b) in enumerate(high):
        h = dense(h, w, b, f"high{i}", relu=i < len(high) - 1)
    nodes.append(helper.make_node("Softmax", [h], ["skill_probs"], axis=-1))
    nodes.append(helper.make_node("ArgMax", [h], ["skill"], axis=1, keepdims=0))
    nodes.append(helper.make_node("Unsqueeze", ["obs", const("axis0", np.array([0], np.int64))], ["obs_k"]))
    a = "obs_k"
    for i, (w, b) in enumerate(skills):  # every skill in one batched MatMul: [1, N, in] x [K, in, out]
        a = dense(a, w, b[:, None, :], f"skill{i}", relu=i < len(skills) - 1)
    nodes.append(helper.make_node("Unsqueeze", ["skill", const("axes02", np.array([0, 2], np.int64))], ["skill_idx"]))
    nodes.append(helper.make_node("Shape", ["observation"], ["batch1"], start=0, end=1))
    nodes.append(
        helper.make_node(
            "Concat",
            [const("one", np.array([1], np.int64)), "batch1", const("act_dim", np.array([act_dim], np.int64))],
            ["idx_shape"],
            axis=0,
        )
    )
    nodes.append(helper.make_node("Expand", ["skill_idx", "idx_shape"], ["skill_idx_full"]))
    nodes.append(helper.make_node("GatherElements", [a, "skill_idx_full"], ["chosen"], axis=0))
    nodes.append(helper.make_node("Squeeze", ["chosen", "axis0"], ["raw_action"]))
    nodes.append(helper.make_node("Min", ["raw_action", const("act_high", limits.act_high)], ["hi"]))
    nodes.append(helper.make_node("Max", ["hi", const("act_low", limits.act_low)], ["action"]))
    obs_dim = high[0][0].shape[0]
    graph = helper.make_graph(
        nodes,
        "dmil_hierarchy",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["batch", obs_dim])],
        [
            helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", act_dim]),
            helper.make_tensor_value_info("skill", TensorProto.INT64, ["batch"]),
            helper.make_tensor_value_info("skill_probs", TensorProto.FLOAT, ["batch", k]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="dmil-deploy")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def export_onnx(params: LevelParams, norm: Normalizer, limits: Limits, path: str | Path) -> None:
    import onnx

    onnx.save(onnx_model(params, norm, limits), str(path))


def onnx_disagreement(path: str | Path, params: LevelParams, norm: Normalizer, limits: Limits) -> str | None:
    """Why the ONNX file does not compute what these weights do (None: it does): it is run by onnxruntime on
    observations spread over the observation limits and compared with `InferenceHierarchy`. A bundle's graph is
    a second copy of its weights, so a graph exported from other weights would serve another policy."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(0)
        given = input_limits(limits, norm)
        obs = rng.uniform(given.obs_low, given.obs_high, (32, len(given.obs_low))).astype(np.float32)
        action, _, probs = session.run(["action", "skill", "skill_probs"], {"observation": obs})
    except Exception as err:  # onnxruntime raises its own types for a graph it cannot load or run
        return f"onnxruntime cannot run it ({type(err).__name__}: {str(err)[:200]})"
    with torch.no_grad():
        want_action, _, want_probs = InferenceHierarchy(params, norm, limits)(torch.from_numpy(obs))
    scale = 1e-4 * (1.0 + np.abs(limits.act_high - limits.act_low).max())
    if np.shape(action) != tuple(want_action.shape) or not np.allclose(action, want_action.numpy(), atol=scale):
        return "its actions differ from the weights' (it was exported from other weights or limits)"
    if not np.allclose(probs, want_probs.numpy(), atol=1e-4):
        return "its skill probabilities differ from the weights' (it was exported from other weights)"
    return None
