"""Every benchmark runs at a smoke size, so none can rot: each writes its JSON with the ratio to the
baseline it measured in the same run (the numbers themselves are `make bench`'s, at full size)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.dvc_stages import ROOT

# module -> (arguments at a smoke size, the key of the JSON that holds the comparison with the baseline)
SMOKE = {
    "loader": (["--views", "{missing}", "--size", "64", "--pairs", "32", "--rounds", "1", "--workers", "0",
                "--breakdown-samples", "8", "--synthetic-objects", "12"], "ratios"),
    "model": (["--smoke", "--rounds", "1"], "ratio_to_default"),
    "pack": (["--views", "{missing}", "--objects", "4", "--rounds", "1"], "ratio"),
    "render": (["--smoke", "--objects", "2", "--sheet", "{tmp}/sheet.png"], "ratio_to_baseline"),
    "step_variants": (["--rounds", "1", "--steps", "1", "--variant", "fine1:model.fine_depth=1"], "ratio"),
    "train_stage": (["--shards", "{packed}/shards", "--split", "{packed}/split.json", "--steps", "4", "--rounds", "1"],
                    "step_time_ratio_to_default"),
    "views_release": (["--objects", "1", "--sizes", "64"], "ratio"),
}


def test_every_benchmark_has_a_smoke_run():
    modules = {p.stem for p in (ROOT / "bench").glob("*.py") if p.stem != "__init__"}
    assert modules == set(SMOKE), f"bench/ modules without a smoke run here: {sorted(modules - set(SMOKE))}"


@pytest.mark.parametrize("name", sorted(SMOKE))
def test_benchmark_runs_at_a_smoke_size(name, tmp_path):
    args, key = SMOKE[name]
    fill = {"missing": str(tmp_path / "no-views"), "tmp": str(tmp_path), "packed": str(tmp_path / "packed")}
    if name == "train_stage":
        from tests.synthetic_views import build_packed
        build_packed(tmp_path / "packed")
    out = tmp_path / f"bench_{name}.json"
    argv = [sys.executable, "-m", f"bench.{name}", *(a.format(**fill) for a in args), "--out", str(out)]
    env = {**os.environ, "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl")}
    run = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, f"{' '.join(argv)}\n{run.stdout[-2000:]}\n{run.stderr[-3000:]}"
    result = json.loads(out.read_text())
    assert any(k.startswith(key) for k in json.dumps(result).split('"')), f"{name}: no {key!r} in {sorted(result)}"
