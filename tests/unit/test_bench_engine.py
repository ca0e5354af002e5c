"""bench.engine: the interleaved loop over several bundles (each bundle's runners see their own pairs), and
--runtimes."""

import numpy as np
import pytest

from bench.engine import main, service_runners, time_interleaved, with_inputs
from service.settings import DEFAULT_MODEL_DIR
from vitapes_bundle.bundle import load_bundle

MINIMAL_DIR = DEFAULT_MODEL_DIR.parent / "vitapes-tag-synth-minimal"


def test_each_bundles_runners_are_fed_their_own_pairs_at_the_batch_asked_for() -> None:
    seen: dict[str, list[tuple[float, int]]] = {"a": [], "b": []}

    def recorder(name: str):
        def run(v: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
            seen[name].append((float(v[0, 0]), len(v)))
            return {}

        return run

    own_a = np.full((8, 1), 1.0, dtype=np.float32)
    own_b = np.full((8, 1), 2.0, dtype=np.float32)
    runners = {"a": with_inputs(recorder("a"), own_a, own_a), "b": with_inputs(recorder("b"), own_b, own_b)}
    shared = np.zeros((8, 1), dtype=np.float32)
    times = time_interleaved(runners, shared, shared, [1, 8], repeats=3)

    assert set(times) == {("a", 1), ("a", 8), ("b", 1), ("b", 8)}
    assert all(len(v) == 3 for v in times.values())
    assert {value for value, _ in seen["a"]} == {1.0}
    assert {value for value, _ in seen["b"]} == {2.0}
    assert sorted({n for _, n in seen["a"]}) == [1, 8]


def test_runtimes_narrows_the_rows_to_those_runtimes_and_keeps_the_fp32_reference() -> None:
    bundle = load_bundle(MINIMAL_DIR)
    runners = service_runners(bundle, threads=1, max_batch=8, explore=False, runtimes=frozenset({"onnxruntime"}))
    assert set(runners) == {"onnxruntime fp32", "onnxruntime int8"}


def test_an_unknown_runtime_is_refused_with_the_names_it_takes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--bundle", str(MINIMAL_DIR), "--out", "unused", "--runtimes", "onnxruntime,tensorrt"])
    assert "['tensorrt']" in capsys.readouterr().err
