"""bench.op_profile: multiply-adds from ORT's recorded shapes, and a real profile of a small graph."""

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from bench.op_profile import kernel_events, main, multiply_adds, profile


def test_multiply_adds_of_a_matrix_product_and_a_conv_from_their_shapes() -> None:
    matmul = {
        "input_type_shape": [{"float": [8, 393, 384]}, {"float": [384, 1536]}],
        "output_type_shape": [{"float": [8, 393, 1536]}],
    }
    conv = {
        "input_type_shape": [{"float": [8, 3, 224, 224]}, {"float": [384, 3, 16, 16]}],
        "output_type_shape": [{"float": [8, 384, 14, 14]}],
    }
    assert multiply_adds("DynamicQuantizeMatMul", matmul) == 8 * 393 * 1536 * 384
    assert multiply_adds("Conv", conv) == 8 * 384 * 14 * 14 * 3 * 16 * 16
    assert multiply_adds("Gelu", matmul) == 0
    assert multiply_adds("MatMul", {}) == 0


def tiny_model(path: Path) -> None:
    """x (B, 4, 8) @ W (8, 16) -> Relu: 4 * 16 * 8 multiply-adds a row of the batch."""
    weight = helper.make_tensor("w", TensorProto.FLOAT, [8, 16], np.ones(128, np.float32).tolist())
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["h"], name="mm"), helper.make_node("Relu", ["h"], ["y"], name="relu")],
        "tiny",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 4, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 4, 16])],
        [weight],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))


def test_a_profile_counts_only_the_calls_after_warm_up_and_its_shares_add_up(tmp_path: Path) -> None:
    tiny_model(tmp_path / "tiny.onnx")
    result = profile(tmp_path / "tiny.onnx", batch=3, calls=4, warmup=2, threads=1)
    ops = {o["op"]: o for o in result["ops"]}
    assert set(ops) == {"MatMul", "Relu"}
    assert abs(sum(o["share"] for o in result["ops"]) - 1) < 1e-3
    assert ops["MatMul"]["gop_per_s"] > 0
    assert ops["Relu"]["gop_per_s"] is None
    assert result["calls"] == 4


def test_the_warm_up_runs_events_are_left_out() -> None:
    def kernel(ts: int) -> dict:
        return {"cat": "Node", "name": "mm_kernel_time", "ts": ts, "dur": 5, "args": {"op_name": "MatMul"}}

    runs = [{"cat": "Session", "name": "model_run", "ts": t, "dur": 50} for t in (0, 100, 200)]
    trace = [*runs, kernel(10), kernel(110), kernel(210), {"cat": "Session", "name": "session_initialization", "ts": 0}]
    assert [e["ts"] for e in kernel_events(trace, skip_runs=1)] == [110, 210]
    assert [e["ts"] for e in kernel_events(trace, skip_runs=0)] == [10, 110, 210]


def test_the_command_writes_its_table_and_refuses_a_missing_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tiny_model(tmp_path / "tiny.onnx")
    assert main(["--model", str(tmp_path / "tiny.onnx"), "--out", str(tmp_path / "out"), "--batch", "2"]) == 0
    assert "| MatMul |" in (tmp_path / "out" / "tiny.b2.md").read_text()
    with pytest.raises(SystemExit) as exit_:
        main(["--model", str(tmp_path / "missing.onnx"), "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2
    assert "no such file" in capsys.readouterr().err
