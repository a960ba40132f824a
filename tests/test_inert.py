"""Keys that the chosen options make inert are named when a stage starts, in one warning line."""
from __future__ import annotations

import subprocess
import sys

import yaml

from pipeline.inert import RULES, inert_keys
from pipeline.params import apply_overrides, parse_params
from tests.dvc_stages import ROOT

BASE = yaml.safe_load((ROOT / "params.yaml").read_text())


def params_with(*overrides: str):
    return parse_params(apply_overrides(BASE, list(overrides)))


def test_every_rule_names_real_keys():
    for rule in RULES:
        for key in rule.keys:
            node = BASE
            for part in key.split("."):
                assert isinstance(node, dict) and part in node, f"{rule.because}: {key} is not a params key"
                node = node[part]


def test_the_default_and_the_paper_profile_name_what_their_options_ignore():
    default = inert_keys(params_with(), ("model", "loss", "train", "render"))
    assert default["model.n_kpt"] == "model.keypoints=dense"
    assert default["render.blender.samples"] == "render.backend is not blender"
    assert "model.fine_depth" not in default and "model.triangulate_iters" not in default  # the default uses them
    paper = yaml.safe_load((ROOT / "profiles" / "paper.yaml").read_text())
    from pipeline.params import apply_profile
    under_paper = inert_keys(parse_params(apply_profile(BASE, paper)), ("model", "loss"))
    for key in ("model.fine_depth", "model.triangulate_iters", "model.svd_centre"):
        assert key in under_paper, key
    assert "model.n_kpt" not in under_paper  # 48 learned keypoints: it matters there
    assert set(inert_keys(params_with(), ("split",))) == set()  # only the asked sections


def test_changing_the_option_makes_the_key_count_again():
    assert "model.n_kpt" in inert_keys(params_with(), ("model",))
    assert "model.n_kpt" not in inert_keys(params_with("model.keypoints=learned"), ("model",))
    assert "train.augment_residual_turn_deg" in inert_keys(params_with("train.augment_residual_turn_p=0"), ("train",))
    assert "train.augment_residual_turn_deg" not in inert_keys(params_with(), ("train",))
    # the network reads RGB times the mask: the training backgrounds never reach it
    assert "train.augment_background_p" in inert_keys(params_with("model.mask_input=true"), ("train",))
    assert "train.augment_background_p" not in inert_keys(params_with("model.mask_input=false"), ("train",))


def test_a_stage_names_its_inert_keys_in_one_warning_line(tmp_path):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(BASE))

    def warnings(stage: str, *args: str) -> list[str]:
        run = subprocess.run([sys.executable, "-m", f"pipeline.stages.{stage}", "--params", str(tmp_path / "params.yaml"),
                              *args], cwd=ROOT, capture_output=True, text=True)
        return [line for line in run.stderr.splitlines() if "params with no effect here" in line]

    missing = str(tmp_path / "missing")
    lines = warnings("render", "--index", missing, "--split", missing, "--out", missing, "--work", missing)
    assert len(lines) == 1 and "WARNING" in lines[0]
    assert "render.blender.engine" in lines[0] and "(render.backend is not blender)" in lines[0]
    assert "render.ray_address" in lines[0] and "model." not in lines[0]  # the render stage's section only
    assert warnings("split", "--index", missing, "--out", missing) == []  # nothing inert in split:
