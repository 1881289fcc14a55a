"""Prometheus text exposition, without a dependency: counters and histograms behind one lock."""

from __future__ import annotations

import bisect
import threading
from collections import defaultdict

ACT_BUCKETS_US = (50, 100, 200, 500, 1000, 2000, 5000, 10000, 50000)
ADAPT_BUCKETS_S = (0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60)


class Histogram:
    def __init__(self, buckets: tuple[float, ...]) -> None:
        self.buckets, self.counts, self.total, self.n = buckets, [0] * (len(buckets) + 1), 0.0, 0

    def observe(self, value: float) -> None:
        self.counts[bisect.bisect_left(self.buckets, value)] += 1
        self.total += value
        self.n += 1

    def lines(self, name: str, labels: str = "") -> list[str]:
        out, cumulative = [], 0
        sep = "," if labels else ""
        for bound, count in zip([*self.buckets, "+Inf"], self.counts, strict=True):
            cumulative += count
            out.append(f'{name}_bucket{{{labels}{sep}le="{bound}"}} {cumulative}')
        tail = f"{{{labels}}}" if labels else ""
        return [*out, f"{name}_sum{tail} {self.total}", f"{name}_count{tail} {self.n}"]


class Metrics:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.acts: dict[str, int] = defaultdict(int)  # by robot
        self.act_latency = Histogram(ACT_BUCKETS_US)
        self.errors: dict[str, int] = defaultdict(int)  # by code
        self.adaptations: dict[str, int] = defaultdict(int)  # by outcome
        self.adapt_seconds = Histogram(ADAPT_BUCKETS_S)
        self.dropped: dict[str, int] = defaultdict(int)  # stale act queries not computed, by robot
        self.limited: dict[str, int] = defaultdict(int)  # actions changed by --max-action-delta, by robot

    def act(self, robot_id: str, compute_us: float) -> None:
        with self.lock:
            self.acts[robot_id] += 1
            self.act_latency.observe(compute_us)

    def drop(self, robot_id: str) -> None:
        with self.lock:
            self.dropped[robot_id] += 1

    def rate_limited(self, robot_id: str) -> None:
        with self.lock:
            self.limited[robot_id] += 1

    def error(self, code: str) -> None:
        with self.lock:
            self.errors[code] += 1

    def adaptation(self, outcome: str, seconds: float | None = None) -> None:
        with self.lock:
            self.adaptations[outcome] += 1
            if seconds is not None:
                self.adapt_seconds.observe(seconds)

    def render(self) -> str:
        with self.lock:
            lines = ["# HELP dmil_act_total act queries answered", "# TYPE dmil_act_total counter"]
            lines += [f'dmil_act_total{{robot="{r}"}} {n}' for r, n in sorted(self.acts.items())]
            lines += [
                "# HELP dmil_act_compute_us server-side compute time of an act query (microseconds)",
                "# TYPE dmil_act_compute_us histogram",
                *self.act_latency.lines("dmil_act_compute_us"),
            ]
            lines += [
                "# HELP dmil_act_dropped_total act queries dropped unanswered: they waited past the client's budget",
                "# TYPE dmil_act_dropped_total counter",
            ]
            lines += [f'dmil_act_dropped_total{{robot="{r}"}} {n}' for r, n in sorted(self.dropped.items())]
            lines += [
                "# HELP dmil_actions_rate_limited_total act replies whose action --max-action-delta changed",
                "# TYPE dmil_actions_rate_limited_total counter",
            ]
            lines += [f'dmil_actions_rate_limited_total{{robot="{r}"}} {n}' for r, n in sorted(self.limited.items())]
            lines += [
                "# HELP dmil_errors_total rejected requests and queries by error code",
                "# TYPE dmil_errors_total counter",
            ]
            lines += [f'dmil_errors_total{{code="{c}"}} {n}' for c, n in sorted(self.errors.items())]
            lines += ["# HELP dmil_adaptations_total adaptations by outcome", "# TYPE dmil_adaptations_total counter"]
            lines += [f'dmil_adaptations_total{{outcome="{o}"}} {n}' for o, n in sorted(self.adaptations.items())]
            lines += [
                "# HELP dmil_adaptation_seconds wall time of successful adaptations",
                "# TYPE dmil_adaptation_seconds histogram",
                *self.adapt_seconds.lines("dmil_adaptation_seconds"),
            ]
        return "\n".join(lines) + "\n"
