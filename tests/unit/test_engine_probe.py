"""service.engines.probe: the winner is the fastest at the max batch within the batch-1 slack; the
cache is used only for the machine, bundle and settings it was measured with."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from service.engines import probe, selection
from service.engines.probe import Measurement, cache_key, pick, read_cache, write_cache
from service.engines.selection import choose
from service.settings import Settings
from tests.unit.test_engine_selection import check
from vitapes_bundle.bundle import Bundle, PrecisionEntry, load_bundle


def m(runtime: str, precision: str, batch1_ms: float, pairs_per_s: float) -> Measurement:
    return Measurement(runtime, precision, batch1_ms, pairs_per_s)


def test_the_fastest_at_the_max_batch_wins_within_the_latency_slack() -> None:
    table = [m("onnxruntime", "fp32", 80, 16.8), m("onnxruntime", "int8", 80, 19.5), m("openvino", "int8", 89, 14.7)]
    winner, why = pick(table)
    assert (winner.runtime, winner.precision) == ("onnxruntime", "int8")
    assert "19.5 pairs/s" in why


def test_a_combination_slow_at_batch_1_loses_however_fast_it_batches() -> None:
    table = [m("onnxruntime", "fp32", 80, 16.8), m("openvino", "int8", 100, 40.0)]  # 1.25x the best latency
    winner, why = pick(table)
    assert (winner.runtime, winner.precision) == ("onnxruntime", "fp32")
    assert "too slow at batch 1: openvino int8" in why


@pytest.fixture
def bundle(tiny_bundle: Path) -> Bundle:
    loaded = load_bundle(tiny_bundle)
    entry = PrecisionEntry(file="model.onnx", method="m", checks=[check("openvino")])
    return dataclasses.replace(loaded, manifest=loaded.manifest.model_copy(update={"precisions": {"fp32": entry}}))


@pytest.fixture(autouse=True)
def avx2_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(selection, "cpu_flags", lambda: {"avx2", "fma"})
    monkeypatch.setattr(selection, "_gpu_available", lambda _: False)


def test_choose_serves_the_measured_winner_and_shows_the_table(bundle: Bundle) -> None:
    table = [m("onnxruntime", "fp32", 80, 16.0), m("openvino", "fp32", 82, 18.0)]
    choice = choose(Settings(), bundle, table)
    assert (choice.runtime, choice.precision, choice.verified) == ("openvino", "fp32", True)
    assert choice.reason.startswith("auto, measured")
    assert choice.measurements == tuple(table)
    unmeasured = choose(Settings(), bundle)
    assert (unmeasured.runtime, unmeasured.precision) == ("onnxruntime", "fp32")
    assert "not measured" in unmeasured.reason


def test_measurements_of_combinations_auto_may_not_serve_are_ignored(bundle: Bundle) -> None:
    table = [m("onnxruntime", "fp32", 80, 16.0), m("openvino", "int8", 60, 40.0)]  # no int8 in this bundle
    choice = choose(Settings(), bundle, table)
    assert (choice.runtime, choice.precision) == ("onnxruntime", "fp32")


def test_the_cache_holds_only_for_the_same_machine_bundle_and_settings(
    bundle: Bundle, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = Settings(data_dir=tmp_path)
    key = cache_key(settings, bundle)
    table = [m("onnxruntime", "fp32", 80, 16.0), m("openvino", "fp32", 82, 18.0)]
    write_cache(settings, key, table)
    assert read_cache(settings, key) == table
    assert (
        read_cache(
            Settings(data_dir=tmp_path, max_batch_size=4, max_pairs_per_request=4),
            cache_key(Settings(max_batch_size=4, max_pairs_per_request=4), bundle),
        )
        is None
    )
    monkeypatch.setattr(probe, "cpu_model", lambda: "another CPU")
    assert read_cache(settings, cache_key(settings, bundle)) is None
    (tmp_path / probe.CACHE_FILE).write_text("{not json")
    assert read_cache(settings, key) is None


def test_the_cache_keeps_a_table_per_bundle(bundle: Bundle, tmp_path: Path) -> None:
    """A server of several models: each bundle's figures stay cached beside the others'."""
    settings = Settings(data_dir=tmp_path)
    key = cache_key(settings, bundle)
    other = {**key, "models": {"model.onnx": "another bundle's sha256"}}
    mine, theirs = [m("onnxruntime", "fp32", 80, 16.0)], [m("onnxruntime", "fp32", 20, 60.0)]
    write_cache(settings, key, mine)
    write_cache(settings, other, theirs)
    assert read_cache(settings, key) == mine
    assert read_cache(settings, other) == theirs
    newer = [m("onnxruntime", "fp32", 70, 17.0)]
    write_cache(settings, key, newer)  # the same bundle measured again: its table is replaced
    assert read_cache(settings, key) == newer
    assert len(json.loads((tmp_path / probe.CACHE_FILE).read_text())["tables"]) == 2


def test_open_engine_probes_once_then_reads_the_cache(
    bundle: Bundle, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    timed: list[tuple[str, str, int]] = []
    speeds = {("onnxruntime", "fp32"): 16.0, ("openvino", "fp32"): 18.0}

    def fake_probe(variants: list[tuple[str, str, int]], *_: Any) -> list[Measurement]:
        timed.extend(variants)
        return [Measurement(r, p, 80 * n, speeds[(r, p)], n) for r, p, n in variants]

    monkeypatch.setattr(selection, "probe", fake_probe)
    monkeypatch.setattr(selection, "cores_available", lambda: 4)
    monkeypatch.setattr(selection, "_open", lambda _s, _b, r, p, _n: (r, p))
    # 3 variants: onnxruntime fp32, openvino fp32, and openvino fp32 with THROUGHPUT streams
    for mode, probes in (("auto", 3), ("auto", 0), ("cached", 0), ("always", 3), ("off", 0)):
        timed.clear()
        engine, choice = selection.open_engine(Settings(data_dir=tmp_path, engine_probe=mode), bundle)
        assert len(timed) == probes, mode
        want = ("onnxruntime", "fp32") if mode == "off" else ("openvino", "fp32")
        assert engine == want, mode  # type: ignore[comparison-overlap]
    timed.clear()
    selection.open_engine(Settings(data_dir=tmp_path / "empty", engine_probe="cached"), bundle)
    assert timed == []  # cached and nothing cached: the ranking, no probe


def test_an_explicit_choice_measured_slower_is_served_with_a_warning(
    bundle: Bundle, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    settings = Settings(data_dir=tmp_path, runtime="onnxruntime", precision="fp32")
    write_cache(
        settings, cache_key(settings, bundle), [m("onnxruntime", "fp32", 80, 16.0), m("openvino", "fp32", 82, 18.0)]
    )
    monkeypatch.setattr(selection, "_open", lambda _s, _b, r, p, _n: (r, p))
    engine, choice = selection.open_engine(settings, bundle)
    assert engine == ("onnxruntime", "fp32")  # type: ignore[comparison-overlap]
    assert "measured openvino fp32 faster" in caplog.text


def test_openvino_is_also_timed_with_throughput_streams_unless_the_workers_are_set(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    found = [("onnxruntime", "fp32"), ("openvino", "int8")]
    monkeypatch.setattr(selection, "cores_available", lambda: 4)
    assert selection.probe_variants(Settings(), found) == [
        ("onnxruntime", "fp32", 1),
        ("openvino", "int8", 1),
        ("openvino", "int8", probe.THROUGHPUT_STREAMS),
    ]
    assert selection.probe_variants(Settings(engine_workers=1), found) == [
        ("onnxruntime", "fp32", 1),
        ("openvino", "int8", 1),
    ]
    monkeypatch.setattr(selection, "cores_available", lambda: 2)  # a stream would have 1 core
    assert len(selection.probe_variants(Settings(), found)) == 2


def test_a_streams_winner_is_served_with_as_many_workers(bundle: Bundle) -> None:
    table = [
        m("onnxruntime", "fp32", 80, 16.0),
        Measurement("openvino", "fp32", 90, 30.0, 2),  # within the slack, and the most pairs/s
        Measurement("openvino", "fp32", 82, 18.0, 1),
    ]
    choice = choose(Settings(), bundle, table)
    assert (choice.runtime, choice.precision, choice.workers) == ("openvino", "fp32", 2)
    assert "served with 2 batches in flight" in choice.reason
    slow = [m("onnxruntime", "fp32", 80, 16.0), Measurement("openvino", "fp32", 160, 30.0, 2)]
    choice = choose(Settings(), bundle, slow)
    assert (choice.runtime, choice.workers) == ("onnxruntime", 1)
    assert "too slow at batch 1: openvino fp32 (2 batches in flight)" in choice.reason


class SleepingEngine:
    """Each call takes 50 ms whatever its batch, and may overlap with another (as streams do)."""

    def infer(self, _inputs: dict[str, Any]) -> dict[str, Any]:
        import time

        time.sleep(0.05)  # simulates an engine call of 50 ms
        return {}


def test_streams_are_timed_with_that_many_batches_in_flight(bundle: Bundle) -> None:
    one = probe.measure(SleepingEngine(), "openvino", "fp32", bundle, 4)  # type: ignore[arg-type]
    two = probe.measure(SleepingEngine(), "openvino", "fp32", bundle, 4, streams=2)  # type: ignore[arg-type]
    assert one.streams == 1
    assert two.streams == 2
    assert 45 < one.batch1_ms < 80
    assert 45 < two.batch1_ms < 80  # a lone client's call, one at a time
    assert 1.6 < two.max_batch_pairs_per_s / one.max_batch_pairs_per_s < 2.2  # two calls overlap


class ScriptedEngine:
    """Each call takes the next of `seconds` on a fake clock: a machine busy with other work for
    most of the probe, and free for one call of each size."""

    def __init__(self, seconds: list[float], clock: list[float]) -> None:
        self.seconds, self.clock = iter(seconds), clock

    def infer(self, _inputs: dict[str, Any]) -> dict[str, Any]:
        self.clock[0] += next(self.seconds)
        return {}


def test_a_burst_of_load_during_the_probe_does_not_make_an_engine_look_slow(
    bundle: Bundle, monkeypatch: pytest.MonkeyPatch
) -> None:
    clock = [0.0]
    monkeypatch.setattr("service.engines.probe.time.perf_counter", lambda: clock[0])
    batch1 = [0.5, 0.08, 0.01, 0.09, 0.07, 0.08]  # one untimed call, then BATCH1_CALLS timed ones
    full = [0.9, 0.4, 0.1, 0.3]  # one untimed, then MAX_BATCH_CALLS
    assert len(batch1) == 1 + probe.BATCH1_CALLS
    assert len(full) == 1 + probe.MAX_BATCH_CALLS
    got = probe.measure(ScriptedEngine(batch1 + full, clock), "onnxruntime", "int8", bundle, 4)  # type: ignore[arg-type]
    assert got.batch1_ms == 10.0  # the undisturbed call, not the median's 80 ms
    assert got.max_batch_pairs_per_s == 40.0  # 4 pairs in the fastest round, 0.1 s


def test_a_table_timed_another_way_is_measured_again(bundle: Bundle, tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    key = cache_key(settings, bundle)
    assert key["timing"] == probe.TIMING
    write_cache(settings, {**key, "timing": "median of the calls"}, [m("onnxruntime", "fp32", 80.0, 10.0)])
    assert read_cache(settings, key) is None


def test_the_registry_names_each_runtime_once_with_its_triton_platform() -> None:
    from service.engines import registry

    assert registry.names() == ("onnxruntime", "openvino")
    assert registry.platform("onnxruntime") == "onnxruntime_onnx"
    assert registry.platform("openvino") == "openvino"
    with pytest.raises(ValueError, match="no runtime named 'tensorflow'; the runtimes are onnxruntime, openvino"):
        registry.platform("tensorflow")
    for machine, order in registry.RANKINGS.items():  # every ranked combination is one a runtime lists
        assert all(p in registry.get(r).precisions for r, p in order), machine
    assert registry.get("onnxruntime").installed()  # the reference always runs


def test_the_registry_serves_exactly_the_names_the_settings_accept() -> None:
    """The settings validate against service.runtime_names (a leaf); the registry's entries agree with it."""
    from service.engines import registry
    from service.runtime_names import PRECISIONS, RUNTIME_NAMES

    assert registry.names() == RUNTIME_NAMES
    assert set().union(*(r.precisions for r in registry.runtimes())) == set(PRECISIONS)
    with pytest.raises(ValueError, match=r"'tensorrt' with \['fp16'\]: its name and precisions must be among"):
        registry.Runtime("tensorrt", "tensorrt_plan", frozenset({"fp16"}), "tensorrt", "service.engines.trt")
    with pytest.raises(ValueError, match="must be among"):
        registry.Runtime("openvino", "openvino", frozenset({"fp8"}), "openvino", "service.engines.openvino_engine")


def test_the_settings_accept_the_registry_s_runtimes_and_refuse_others() -> None:
    from pydantic import ValidationError

    assert Settings(runtime="openvino").runtime == "openvino"
    assert Settings().runtime == "auto"
    with pytest.raises(
        ValidationError, match=r"unknown runtime 'tensorrt'; VITAPES_RUNTIME accepts auto \| onnxruntime"
    ):
        Settings(runtime="tensorrt")


def test_a_runtime_that_is_not_installed_is_refused_and_never_imported(
    bundle: Bundle, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    from service.engines import registry

    monkeypatch.setattr(registry.Runtime, "installed", lambda self: self.name != "openvino")
    monkeypatch.delitem(sys.modules, "service.engines.openvino_engine", raising=False)
    choice = choose(Settings(), bundle)
    assert (choice.runtime, choice.precision) == ("onnxruntime", "fp32")
    assert "openvino fp32: the openvino package is not installed" in choice.reason
    assert probe.runtime_versions().keys() == {"onnxruntime"}
    with pytest.raises(ValueError, match="cannot serve openvino fp32: the openvino package is not installed"):
        choose(Settings(runtime="openvino", precision="fp32"), bundle)
    assert "service.engines.openvino_engine" not in sys.modules
