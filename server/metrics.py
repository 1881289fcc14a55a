"""Prometheus metrics with `prometheus_client`, in a registry of each app's own (several apps in one process, as in
tests, never share a series). The names and labels are the ones the server has always exposed (docs/protocol.md):
`_created` series are turned off, so nothing new appears beside them."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, disable_created_metrics
from prometheus_client.exposition import choose_encoder

ACT_BUCKETS_US = (50, 100, 200, 500, 1000, 2000, 5000, 10000, 50000)
ADAPT_BUCKETS_S = (0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60)

disable_created_metrics()  # process-wide; the server's series are counters and histograms without `_created`


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.acts = Counter("dmil_act_total", "act queries answered", ["robot"], registry=r)
        self.act_latency = Histogram(
            "dmil_act_compute_us", "server-side compute time of an act query (microseconds)",
            buckets=ACT_BUCKETS_US, registry=r,
        )  # fmt: skip
        self.dropped = Counter(
            "dmil_act_dropped_total", "act queries dropped unanswered: they waited past the client's budget",
            ["robot"], registry=r,
        )  # fmt: skip
        self.limited = Counter(
            "dmil_actions_rate_limited_total", "act replies whose action --max-action-delta changed", ["robot"],
            registry=r,
        )  # fmt: skip
        self.errors = Counter("dmil_errors_total", "rejected requests and queries by error code", ["code"], registry=r)
        self.adaptations = Counter("dmil_adaptations_total", "adaptations by outcome", ["outcome"], registry=r)
        self.adapt_seconds = Histogram(
            "dmil_adaptation_seconds", "wall time of successful adaptations", buckets=ADAPT_BUCKETS_S, registry=r
        )
        self.record_episodes = Counter(
            "dmil_record_episodes_total", "episodes the flight recorder finished and kept", registry=r
        )
        self.record_dropped_frames = Counter(
            "dmil_record_dropped_total", "acts not recorded: the recorder's queue was full", registry=r
        )
        self.record_errors = Counter(
            "dmil_record_errors_total", "times recording stopped, by reason (budget, disk, internal)", ["reason"],
            registry=r,
        )  # fmt: skip
        self.record_deletions = Counter(
            "dmil_record_deleted_total", "recorded episodes deleted to make room (budget, robot_cap)", ["why"],
            registry=r,
        )  # fmt: skip
        self._acted: dict[str, object] = {}  # robot id -> its dmil_act_total child: one dict read on the act path

    def act(self, robot_id: str, compute_us: float) -> None:
        child = self._acted.get(robot_id)
        if child is None:
            child = self._acted.setdefault(robot_id, self.acts.labels(robot=robot_id))
        child.inc()
        self.act_latency.observe(compute_us)

    def drop(self, robot_id: str) -> None:
        self.dropped.labels(robot=robot_id).inc()

    def rate_limited(self, robot_id: str) -> None:
        self.limited.labels(robot=robot_id).inc()

    def error(self, code: str) -> None:
        self.errors.labels(code=code).inc()

    def adaptation(self, outcome: str, seconds: float | None = None) -> None:
        self.adaptations.labels(outcome=outcome).inc()
        if seconds is not None:
            self.adapt_seconds.observe(seconds)

    def record_episode(self) -> None:
        self.record_episodes.inc()

    def record_dropped(self) -> None:
        self.record_dropped_frames.inc()

    def record_error(self, reason: str) -> None:
        self.record_errors.labels(reason=reason).inc()

    def record_deleted(self, count: int, why: str) -> None:
        if count:
            self.record_deletions.labels(why=why).inc(count)

    def render(self, accept: str | None = None) -> tuple[bytes, str]:
        """The exposition and its content type, as the client's Accept header asks (Prometheus' text format
        0.0.4 by default; OpenMetrics when asked for)."""
        encoder, content_type = choose_encoder(accept)
        return encoder(self.registry), content_type
