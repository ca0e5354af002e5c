"""The service's Prometheus registry: the process, platform and GC collectors are on it (a scraper
expects them on every Python exporter), and every metric and label the service defines follows
Prometheus's naming conventions (https://prometheus.io/docs/practices/naming/), so a new metric that
breaks them fails here rather than on a dashboard."""

from __future__ import annotations

import re
import sys

import pytest
from prometheus_client import generate_latest
from prometheus_client.metrics_core import Metric

from service.serving.batcher import BatchStats
from service.serving.metrics import Metrics

NAME = re.compile(r"[a-zA-Z_:][a-zA-Z0-9_:]*")
SNAKE = re.compile(r"[a-z][a-z0-9]*(_[a-z0-9]+)*")
LABEL = re.compile(r"[a-zA-Z_][a-zA-Z0-9_]*")
PREFIX = "vitapes_"
# Base units only (seconds, bytes), or a plural count of what the metric counts.
UNITS = ("seconds", "bytes", "ratio", "pairs", "requests", "batches")
NOT_BASE_UNITS = ("milliseconds", "microseconds", "ms", "us", "minutes", "hours", "kilobytes", "megabytes", "kb", "mb")
# Suffixes the client library adds to samples; on a metric's own name they would collide with them.
RESERVED_SUFFIXES = ("_total", "_count", "_sum", "_bucket", "_created", "_info")
# Labels the library adds to histogram and summary samples.
LIBRARY_LABELS = {"histogram": {"le"}, "summary": {"quantile"}}


def _exercised() -> Metrics:
    """A Metrics with every series observed once, so each family has samples that carry its labels."""
    metrics = Metrics(max_batch_size=4)
    metrics.add_model("m")
    metrics.observe_batch(BatchStats(batch_size=2, requests=1, queue_ms=(1.0,), inference_ms=3.0, ok=True), "m")
    metrics.observe_request("/predict", 200)
    metrics.observe_served("/predict", 2, 5.0, "m")
    metrics.prometheus({"m": 0})
    return metrics


def _own_families() -> list[Metric]:
    families = list(_exercised().registry.collect())
    return [f for f in families if not f.name.startswith(("process_", "python_"))]


def test_the_registry_has_the_process_platform_and_gc_collectors() -> None:
    text = _exercised().prometheus({}).decode()
    assert "python_info{" in text
    assert "python_gc_objects_collected_total{" in text
    if sys.platform.startswith("linux"):
        assert "process_resident_memory_bytes " in text
        assert "process_cpu_seconds_total " in text


def test_each_instance_has_its_own_registry() -> None:
    """Two apps in one process (as the tests build them) must not share or collide on series."""
    first, second = Metrics(max_batch_size=2), Metrics(max_batch_size=2)
    first.observe_request("/predict", 200)
    assert b'vitapes_requests_total{endpoint="/predict",status="200"} 1.0' in generate_latest(first.registry)
    assert b"vitapes_requests_total{" not in generate_latest(second.registry)


def test_every_service_family_has_samples() -> None:
    """The naming checks below read label names from samples: a family without any would go unchecked."""
    families = _own_families()
    assert families
    assert all(f.samples for f in families), [f.name for f in families if not f.samples]


def _name_problems(family: Metric) -> list[str]:
    name, problems = family.name, []
    if not NAME.fullmatch(name) or not SNAKE.fullmatch(name):
        problems.append("not snake_case")
    if not name.startswith(PREFIX):
        problems.append(f"no {PREFIX} prefix")
    if name.endswith(RESERVED_SUFFIXES):  # the library strips _total from a counter's family name
        problems.append("ends in a suffix the library adds")
    words = name.split("_")
    if any(unit in words for unit in NOT_BASE_UNITS):
        problems.append("not a base unit")
    if family.type in ("histogram", "summary") and words[-1] not in UNITS:
        problems.append(f"a {family.type} without a unit suffix")
    if family.type == "counter" and not all(s.name.endswith(("_total", "_created")) for s in family.samples):
        problems.append("a counter whose samples do not end in _total")
    return problems


def _label_problems(family: Metric) -> list[str]:
    library = LIBRARY_LABELS.get(family.type, set())
    names = {label for s in family.samples for label in s.labels} - library
    problems = [f"label {label!r} is not a valid name" for label in names if not LABEL.fullmatch(label)]
    problems += [f"label {label!r} starts with __ (reserved)" for label in names if label.startswith("__")]
    problems += [f"label {label!r} is not snake_case" for label in names if not SNAKE.fullmatch(label)]
    return problems


@pytest.mark.parametrize("family", _own_families(), ids=lambda f: f.name)
def test_names_follow_the_prometheus_conventions(family: Metric) -> None:
    assert _name_problems(family) + _label_problems(family) == []
