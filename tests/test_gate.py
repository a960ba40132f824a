"""The regression gate on hand-made metrics files."""
import json

import pytest

from pipeline.stages.gate import main


def _write(path, mae, acc30, split="test", method="sacpose"):
    path.write_text(json.dumps({split: {method: {"pairs": 10, "mae_deg": mae, "acc30": acc30, "acc15": 0.1}}}))
    return path


@pytest.fixture
def params(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("gate:\n  max_mae_increase_deg: 2.0\n  max_acc30_drop: 0.05\n")
    return path


@pytest.mark.parametrize("mae, acc30, code", [
    (20.0, 0.80, 0),   # unchanged
    (21.9, 0.76, 0),   # within both tolerances
    (22.5, 0.80, 1),   # mAE rose by 2.5 > 2.0
    (20.0, 0.74, 1),   # Acc@30 fell by 0.06 > 0.05
    (15.0, 0.90, 0),   # better
])
def test_gate_exit_codes(tmp_path, params, mae, acc30, code, caplog):
    baseline = _write(tmp_path / "baseline.json", 20.0, 0.80)
    current = _write(tmp_path / "eval.json", mae, acc30)
    assert main(["--params", str(params), "--metrics", str(current), "--baseline", str(baseline)]) == code
    if code:
        assert "gate:" in caplog.text and "more than gate." in caplog.text


def test_gate_names_unusable_files(tmp_path, params, caplog):
    baseline = _write(tmp_path / "baseline.json", 20.0, 0.80, method="other")
    current = _write(tmp_path / "eval.json", 20.0, 0.80)
    assert main(["--params", str(params), "--metrics", str(current), "--baseline", str(baseline)]) == 2
    assert "baseline.json: has no test.sacpose entry" in caplog.text
    assert main(["--params", str(params), "--metrics", str(tmp_path / "nope.json"), "--baseline", str(baseline)]) == 2
    assert "nope.json: metrics file not found" in caplog.text
