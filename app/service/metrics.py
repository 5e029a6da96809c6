"""``GET /metrics``: the Prometheus text format, with ``prometheus-client``.

What the solves record (jobs, iterations, planner calls, webhook deliveries) is read from the database at
each scrape, so the numbers are right whichever process did the work: the server's solve processes, a
worker on another machine, or a server that ran before a restart. What only this server process sees (HTTP
requests, the analyses it ran) is counted in memory, per process. The counters read from the database count
the stored records: deleting jobs lowers them, which Prometheus takes for a counter reset.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

from app.service.repository import HistogramCounts, Repository

PREFIX = "tensorcoord"
SOLVE_BUCKETS = (0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800, 3600)
ITERATION_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)
LATENCY_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60)
ANALYSIS_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 120)
HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10)
CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    """One server process's registry: the stored numbers plus its own HTTP and analysis measurements."""

    def __init__(self, repository: Repository):
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(StoredMetrics(repository))
        self.http_requests = Counter(
            f"{PREFIX}_http_requests",
            "HTTP requests answered by this server process",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.http_duration = Histogram(
            f"{PREFIX}_http_request_duration_seconds",
            "time to answer an HTTP request (an event stream: its whole life)",
            ["method", "route"],
            buckets=HTTP_BUCKETS,
            registry=self.registry,
        )
        self.analysis_duration = Histogram(
            f"{PREFIX}_analysis_duration_seconds",
            "time of one analysis (POST /analyze, the dashboard's), by outcome",
            ["outcome"],
            buckets=ANALYSIS_BUCKETS,
            registry=self.registry,
        )

    def render(self) -> bytes:
        """The text exposition; it queries the database, so call it in a thread."""
        return generate_latest(self.registry)


class StoredMetrics(Collector):
    def __init__(self, repository: Repository):
        self.repository = repository

    def collect(self) -> Iterator[Metric]:
        snapshot = self.repository.metrics_snapshot(
            solve_buckets=SOLVE_BUCKETS, iteration_buckets=ITERATION_BUCKETS, latency_buckets=LATENCY_BUCKETS
        )
        jobs = GaugeMetricFamily(f"{PREFIX}_jobs", "jobs by status", labels=["status"])
        for status, count in snapshot.jobs_by_status.items():
            jobs.add_metric([status], count)
        yield jobs
        yield GaugeMetricFamily(
            f"{PREFIX}_queue_depth", "jobs waiting to run", value=snapshot.jobs_by_status.get("queued", 0)
        )
        yield _histogram(
            f"{PREFIX}_solve_duration_seconds",
            "start to end of finished solves, by status",
            ["status"],
            snapshot.solve_durations,
        )
        yield _histogram(
            f"{PREFIX}_iteration_duration_seconds",
            "one iteration of the loop (plan, analyse, constraints)",
            [],
            snapshot.iteration_durations,
        )
        yield from _planner_metrics(snapshot.planner)
        yield from _profile_metrics(snapshot.profiles)
        yield _histogram(
            f"{PREFIX}_planner_latency_seconds",
            "one planner call (its retries included), by planner and model",
            ["planner", "model"],
            snapshot.planner_latency,
        )
        deliveries = CounterMetricFamily(
            f"{PREFIX}_webhook_deliveries", "webhook delivery attempts by outcome", labels=["outcome"]
        )
        for outcome in ("delivered", "failed"):
            deliveries.add_metric([outcome], snapshot.deliveries_by_status.get(outcome, 0))
        yield deliveries
        yield GaugeMetricFamily(
            f"{PREFIX}_webhook_deliveries_pending",
            "webhook attempts waiting to be sent",
            value=snapshot.deliveries_by_status.get("pending", 0),
        )


def _profile_metrics(rows: dict[str, dict[str, Any]]) -> Iterator[Metric]:
    calls = CounterMetricFamily(f"{PREFIX}_llm_profile_calls", "LLM planner calls by profile", labels=["profile"])
    tokens = CounterMetricFamily(
        f"{PREFIX}_llm_profile_tokens", "LLM tokens by profile and kind", labels=["profile", "kind"]
    )
    cost = CounterMetricFamily(
        f"{PREFIX}_llm_profile_cost_usd", "LLM cost in US dollars by profile (from its prices)", labels=["profile"]
    )
    for profile, row in rows.items():
        calls.add_metric([profile], row["calls"])
        tokens.add_metric([profile, "prompt"], row["prompt_tokens"])
        tokens.add_metric([profile, "completion"], row["completion_tokens"])
        cost.add_metric([profile], row["cost_usd"])
    yield from (calls, tokens, cost)


def _planner_metrics(rows: dict[tuple[str, str], dict[str, Any]]) -> Iterator[Metric]:
    labels = ["planner", "model"]
    calls = CounterMetricFamily(f"{PREFIX}_planner_calls", "planner calls (one per agent and iteration)", labels=labels)
    tokens = CounterMetricFamily(f"{PREFIX}_planner_tokens", "LLM tokens by kind", labels=[*labels, "kind"])
    errors = CounterMetricFamily(
        f"{PREFIX}_planner_errors", "planner calls that met an error, by kind of error", labels=[*labels, "kind"]
    )
    fallbacks = CounterMetricFamily(
        f"{PREFIX}_planner_fallbacks",
        "planner calls answered by the fallback plan, by the kind of error that made them fall back",
        labels=[*labels, "kind"],
    )
    for (planner, model), row in rows.items():
        calls.add_metric([planner, model], row["calls"])
        tokens.add_metric([planner, model, "prompt"], row["prompt_tokens"])
        tokens.add_metric([planner, model, "completion"], row["completion_tokens"])
        for kind, count in sorted(row["errors"].items()):
            errors.add_metric([planner, model, kind], count)
        for kind, count in sorted(row["fallbacks"].items()):
            fallbacks.add_metric([planner, model, kind], count)
    yield from (calls, tokens, errors, fallbacks)


def _histogram(
    name: str, documentation: str, labels: list[str], series: dict[tuple[str, ...], HistogramCounts]
) -> HistogramMetricFamily:
    family = HistogramMetricFamily(name, documentation, labels=labels)
    for label_values, counts in series.items():
        buckets = [(_bound(b), float(n)) for b, n in zip(counts.bounds, counts.cumulative)]
        buckets.append(("+Inf", float(counts.count)))
        family.add_metric(list(label_values), buckets, counts.total)
    return family


def _bound(value: float) -> str:
    return repr(float(value))
