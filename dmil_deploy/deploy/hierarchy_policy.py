"""A hierarchy ready to act: `HierarchyPolicy`, the bundle's meta-trained hierarchy (`meta_trained_policy`) or one
that `deploy.adaptation.adapt` returned. Every observation is validated and clamped to the bundle's observation
limits, the fastest of three backends (numpy, onnxruntime, torch; chosen by a quick measurement) computes the
action, and an action that is not finite is never returned.
"""

from __future__ import annotations

import copy
import datetime as dt
import math
import threading
import time
from pathlib import Path

import numpy as np
import torch

from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.data.future import FutureLookup
from dmil_deploy.deploy.adaptation_report import AdaptationReport
from dmil_deploy.deploy.bundle import Bundle, code_version, write_bundle
from dmil_deploy.deploy.graph import InferenceHierarchy, folded_layers, input_limits
from dmil_deploy.settings import BACKENDS, InputError, check_backend


class HierarchyPolicy:
    """A hierarchy with these parameters, ready to act: adapted (with the `report` of its adaptation) or the
    bundle's meta-trained one (`report` None).

    A hierarchy conditioned on a future state (data/future.py) keeps a `lookup` in the demonstrations it was
    adapted on (else the one its bundle records, else none: the condition is then the current state itself) and
    computes each step's condition with it; `reset()` starts a new episode."""

    def __init__(
        self,
        bundle: Bundle,
        params: LevelParams,
        report: AdaptationReport | None = None,
        backend: str = "auto",
        lookup: FutureLookup | None = None,
    ) -> None:
        self.bundle, self.params, self.report = bundle, params, report
        self.obs_dim, self.act_dim = bundle.obs_dim, bundle.act_dim
        self.limits = bundle.limits
        self.condition = bundle.normalizer.condition
        self.lookup = lookup if lookup is not None else bundle.lookup()
        self._episode = None  # the client's episode mark last seen (mark_episode)
        self._lookup_lock = threading.Lock()  # one robot's acts moving its lookup one at a time
        given = input_limits(self.limits, bundle.normalizer)  # the observation's, and a condition's after them
        self._obs_low, self._obs_high = given.obs_low, given.obs_high
        self._low, self._high = self.limits.act_low, self.limits.act_high
        high, skills = folded_layers(params, bundle.normalizer)
        if not all(np.isfinite(w).all() and np.isfinite(b).all() for w, b in (*high, *skills)):
            raise InputError("diverged", "the weights overflow float32 once the normalisation is folded in")
        self._np_high = high[:-1]
        self._np_logits = high[-1]
        # per skill, its layers as separate contiguous arrays: indexing [K, in, out] costs a numpy call per layer
        self._np_skills = [
            [(np.ascontiguousarray(w[z]), np.ascontiguousarray(b[z])) for w, b in skills]
            for z in range(len(skills[0][0]))
        ]
        self._torch = InferenceHierarchy(params, bundle.normalizer, self.limits).eval()
        self._ort = None
        self.backend_timings_us: dict[str, float] = {}
        self.backend = self._choose_backend(backend)
        self._forward = self.raw_forward(self.backend)  # bound once: act() is on the control loop's hot path
        self._shape = (self.obs_dim,)

    # -- validation
    def _check(self, obs: np.ndarray) -> np.ndarray:
        if type(obs) is not np.ndarray or obs.dtype != np.float32:
            obs = np.asarray(obs, dtype=np.float32)
        if obs.shape != self._shape:
            raise InputError("bad_size", f"observation has shape {obs.shape}; expected ({self.obs_dim},)")
        # One reduction instead of an elementwise mask: NaN or inf anywhere makes the sum non-finite. In float64,
        # finite float32 values cannot overflow it.
        if not math.isfinite(obs.sum(dtype=np.float64)):
            raise InputError("non_finite", "observation contains NaN or inf")
        return obs

    def check_on(self, observations: np.ndarray) -> None:
        """The actions on these observations are finite, by the serving backend and the batched graph (an
        adaptation's last check)."""
        inputs = self._inputs(observations)
        for x in (inputs[0], inputs[len(inputs) // 2], inputs[-1]):
            if not np.isfinite(self._forward(np.ascontiguousarray(x, np.float32))[0]).all():
                raise InputError("diverged", f"the adapted policy's actions ({self.backend}) are not finite")
        actions, _ = self.act_batch(observations)
        if not np.isfinite(actions).all():
            raise InputError("diverged", "the adapted policy's actions on the demonstration states are not finite")

    # -- backends (raw forward passes, no validation)
    def _numpy(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        obs = np.minimum(np.maximum(obs, self._obs_low), self._obs_high)  # the identity inside the limits
        h = obs
        for w, b in self._np_high:
            h = np.maximum(h @ w + b, 0.0)
        w, b = self._np_logits
        z = int(np.argmax(h @ w + b))
        *hidden, (w, b) = self._np_skills[z]  # only the chosen skill runs
        a = obs
        for w_i, b_i in hidden:
            a = np.maximum(a @ w_i + b_i, 0.0)
        a = a @ w + b
        return np.minimum(np.maximum(a, self._low), self._high), z

    def _onnx(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        action, skill, _ = self._ort_session().run(None, {"observation": obs[None]})
        return action[0], int(skill[0])

    def _torch_forward(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        with torch.inference_mode():
            action, skill, _ = self._torch(torch.from_numpy(obs[None]))
        return action[0].numpy(), int(skill[0])

    def _ort_session(self):
        if self._ort is None:
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            self._ort = ort.InferenceSession(self._onnx_bytes(), opts, providers=["CPUExecutionProvider"])
        return self._ort

    def _onnx_bytes(self) -> bytes:
        from dmil_deploy.deploy.graph import onnx_model

        return onnx_model(self.params, self.bundle.normalizer, self.limits).SerializeToString()

    def _available(self) -> list[str]:
        try:
            import onnxruntime  # noqa: F401

            return list(BACKENDS)
        except ImportError:
            return ["numpy", "torch"]

    def raw_forward(self, backend: str):
        return {"numpy": self._numpy, "onnxruntime": self._onnx, "torch": self._torch_forward}[backend]

    def _with_condition(self, obs: np.ndarray) -> np.ndarray:
        """The graph's input for one checked observation: itself, or [it, its condition] (the lookup moves on)."""
        if self.condition is None:
            return obs
        if self.lookup is None:
            cond = obs[self.condition]
        else:
            with self._lookup_lock:
                cond = self.lookup.condition(obs)
        return np.concatenate([obs, cond]).astype(np.float32, copy=False)

    def _inputs(self, observations: np.ndarray) -> np.ndarray:
        """The graph's inputs for consecutive observations [N, obs_dim], as one episode from its start (a copy of
        the lookup: the policy's own is not moved)."""
        observations = np.asarray(observations, np.float32)
        if self.condition is None:
            return observations
        if self.lookup is None:
            return np.hstack([observations, observations[:, self.condition]])
        lookup = copy.deepcopy(self.lookup)
        lookup.reset()
        return np.hstack([observations, np.stack([lookup.condition(o) for o in observations])])

    def _choose_backend(self, backend: str) -> str:
        if check_backend(backend) != "auto":
            return backend
        obs = self._inputs(np.asarray(self.bundle.normalizer.obs_mean, np.float32)[None])[0]
        for name in self._available():
            fn = self.raw_forward(name)
            fn(obs)  # warm-up (builds the onnxruntime session)
            times = []
            for _ in range(30):
                t = time.perf_counter()
                fn(obs)
                times.append(time.perf_counter() - t)
            self.backend_timings_us[name] = float(np.median(times) * 1e6)
        return min(self.backend_timings_us, key=self.backend_timings_us.get)

    # -- the policy interface
    def act(self, obs) -> tuple[np.ndarray, int]:
        """One observation -> (action clipped to the bounds, chosen skill). The observation is clamped to the
        bundle's limits first; an action that is not finite is never returned (InputError "bad_action")."""
        obs = self._check(obs)
        action, skill = self._forward(obs if self.condition is None else self._with_condition(obs))
        if not math.isfinite(action.sum(dtype=np.float64)):
            raise InputError("bad_action", "the policy produced a non-finite action; hold")
        return action, skill

    def reset(self) -> None:
        """A new episode: a conditioned policy's lookup starts again from its demonstrations' first states."""
        if self.lookup is not None:
            with self._lookup_lock:
                self.lookup.reset()

    def mark_episode(self, episode) -> None:
        """An act's episode mark (the client's, docs/protocol.md; None: it sends none): where it changes from the
        last one seen, a new episode starts (`reset`). A policy without a lookup keeps nothing to reset."""
        if self.lookup is None or episode is None or episode == self._episode:
            return
        self._episode = episode
        self.reset()

    def act_batch(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """Many observations [N, obs_dim] -> (actions [N, act_dim], skills [N]); a conditioned policy reads them as
        one episode from its start."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise InputError("bad_size", f"observations have shape {obs.shape}; expected (N, {self.obs_dim})")
        if not np.isfinite(obs).all():
            raise InputError("non_finite", "observations contain NaN or inf")
        with torch.inference_mode():
            action, skill, _ = self._torch(torch.from_numpy(self._inputs(obs)))
        return action.numpy(), skill.numpy()  # check_on() checks these at adaptation time

    def save(self, out: str | Path, name: str | None = None) -> Path:
        """This policy as a bundle of its own (runs with onnxruntime alone), with its parent's provenance."""
        spec = copy.deepcopy(self.bundle.spec)
        spec["name"] = name or Path(out).name
        spec["provenance"] = {
            "adapted_from": {"name": self.bundle.name, "provenance": self.bundle.spec["provenance"]},
            "adaptation": self.report.to_dict() if self.report else None,
            "demonstration_digest": self.report.demo_digest if self.report else None,
            "code_version": code_version(),
            "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        }
        spec.pop("retrieval", None)  # what it retrieved is in its weights: an adapted bundle carries no index
        if self.lookup is not None:  # the demonstrations it looks its condition up in ride along in the spec
            spec["conditioning"] |= self.lookup.to_dict()
        return write_bundle(out, spec, self.bundle.model, self.params)


def meta_trained_policy(bundle: Bundle, backend: str = "auto") -> HierarchyPolicy:
    """The bundle's meta-trained hierarchy, unadapted (what a robot gets before its first /adapt)."""
    return HierarchyPolicy(bundle, bundle.params, None, backend)
