"""The parameter contract: params.yaml -> typed frozen dataclasses, with errors that teach."""
import dataclasses
from pathlib import Path

import pytest
import yaml

from pipeline.config import to_mapping
from pipeline.params import (Params, ParamsError, apply_profile, load_params, parse_params, profile_overrides,
                             section_digest)
from sacpose.config import model_preset


def test_repository_params_load_and_name_every_setting(repo_root):
    params = load_params(repo_root / "params.yaml")
    written = yaml.safe_load((repo_root / "params.yaml").read_text())

    def missing(full, given, prefix=""):
        out = []
        for key, value in full.items():
            if key not in given:
                out.append(prefix + key)
            elif isinstance(value, dict):
                out += missing(value, given[key], f"{prefix}{key}.")
        return out

    # params.yaml is the single source of every setting: no field silently takes a code default
    assert missing(to_mapping(params), written) == []


def test_sections_are_frozen_dataclasses(repo_root):
    params = load_params(repo_root / "params.yaml")
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.render.image_size = 3  # type: ignore[misc]


@pytest.mark.parametrize("data, message", [
    ({"render": {"backend": "blendr"}}, "render.backend: 'blendr' is not one of pyrender, blender"),
    ({"renderr": {}}, "params: unknown key(s) renderr; known keys are"),
    ({"meshes": {"objects_per_category": "many"}}, "meshes.objects_per_category: 'many' is not an integer"),
    ({"meshes": {"objects_per_category": 0}}, "meshes.objects_per_category: 0 is below the minimum 1"),
    ({"split": {"val_fraction": 1.5}}, "split.val_fraction: 1.5 is above the maximum 0.9"),
    ({"train": {"deterministic": "yes"}}, "train.deterministic: 'yes' is not a boolean"),
    ({"meshes": {"seeed": 1}}, "meshes: unknown key(s) seeed; known keys are"),
    ({"render": {"radius_range": [1.5]}}, "render.radius_range: [1.5] must have 2 items"),
    ({"meshes": {"categories": "mug"}}, "meshes.categories: 'mug' is not a list"),
    ({"evaluate": {"linemod": {"root": 3}}}, "evaluate.linemod.root: 3 is not str or null"),
    ({"evaluate": {"linemod": {"objects": []}}}, "evaluate.linemod: objects: empty"),
    ({"evaluate": {"linemod": {"pairs_per_object": 0}}}, "evaluate.linemod.pairs_per_object: 0 is below the minimum 1"),
    ({"evaluate": {"linemod": {"max_pair_angle_deg": 200}}}, "evaluate.linemod.max_pair_angle_deg: 200.0 is above"),
    ({"evaluate": {"co3d": {"background": "white"}}}, "evaluate.co3d.background: 'white' is not one of keep, black"),
    ({"evaluate": {"co3d": {"categories": []}}}, "evaluate.co3d: categories: empty"),
    ({"evaluate": {"co3d": {"rooot": "/x"}}}, "evaluate.co3d: unknown key(s) rooot"),
])
def test_bad_values_are_named_with_what_is_allowed(data, message):
    with pytest.raises(ParamsError) as err:
        parse_params(data, "params.yaml")
    assert message in str(err.value)
    assert str(err.value).startswith("params.yaml: ")


def test_ints_are_accepted_for_floats_and_tuples_are_built():
    params = parse_params({"split": {"val_fraction": 0, "test_categories": ["mug", "car"]}})
    assert params.split.val_fraction == 0.0 and isinstance(params.split.val_fraction, float)
    assert params.split.test_categories == ("mug", "car")


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ParamsError, match="params file not found"):
        load_params(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("meshes: [unclosed\n")
    with pytest.raises(ParamsError, match="bad.yaml: not valid YAML"):
        load_params(bad)
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ParamsError, match="top level must be a mapping"):
        load_params(listy)


def test_section_digest_is_stable_and_sensitive():
    a, b = Params(), parse_params({"meshes": {"seed": 1}})
    assert section_digest(a.meshes) == section_digest(Params().meshes)
    assert section_digest(a.meshes) != section_digest(b.meshes)
    assert section_digest(a.render) == section_digest(b.render)


def test_code_defaults_are_params_yaml(repo_root):
    # params.yaml is where every default lives; the dataclass defaults (for library users:
    # SACPose(), RenderConfig() ...) must say the same, or a library user trains another model
    assert Params() == load_params(repo_root / "params.yaml")


def test_paper_profile_is_valid_and_has_the_papers_settings(repo_root):
    paper = load_params(repo_root / "params.yaml", profile=repo_root / "profiles" / "paper.yaml")
    assert (paper.model.image_size, paper.model.embed_dim, paper.model.depth, paper.model.num_heads) == (224, 768, 12, 12)
    assert (paper.train.optimizer, paper.train.lr, paper.train.batch_size, paper.train.epochs) == ("adam", 2e-4, 80, 400)
    assert paper.render.image_size == 512 and paper.render.blender.samples == 128
    # the library's croco_vitb preset is the same model, less the keypoint encoder and the gradient floor
    assert paper.model == model_preset("croco_vitb", keypoint_encoder=False, svd_gradient_floor=1e-6)
    m, loss = paper.model, paper.loss
    assert (m.keypoints, m.n_kpt, m.patch_embed, m.canonical_inplane, m.keypoint_encoder, m.points) == \
        ("learned", 48, "linear", False, False, "ray")
    assert (m.interaction_depth, m.keypoint_depth, m.correspondence_depth) == (3, 4, 4)
    assert m.svd_gradient_floor <= 1e-6 and loss.geometry_weight == 0 and loss.match_weight == 0 and loss.rec_weight == 1
    assert (loss.rec_weight, loss.mask_weight, loss.rot_weight, loss.pts_weight, loss.alpha) == (1, 10, 2, 1, 0.3)


def test_a_stage_with_bad_params_says_so_in_one_line_and_exits_2(tmp_path):
    import subprocess
    import sys
    bad = tmp_path / "params.yaml"
    bad.write_text("render:\n  backend: blendr\n")
    result = subprocess.run([sys.executable, "-m", "pipeline.stages.split", "--params", str(bad), "--index",
                             str(tmp_path / "index.parquet"), "--out", str(tmp_path / "split.json")], capture_output=True,
                            text=True, cwd=Path(__file__).resolve().parents[1], timeout=120)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: render.backend: 'blendr' is not one of "), \
        result.stderr
    assert "Traceback" not in result.stderr


def test_a_profile_lists_only_what_it_changes(repo_root):
    base = yaml.safe_load((repo_root / "params.yaml").read_text())
    profile = yaml.safe_load((repo_root / "profiles" / "paper.yaml").read_text())

    def unchanged(b, p, prefix=""):
        out = []
        for key, value in p.items():
            if isinstance(value, dict):
                out += unchanged(b[key], value, f"{prefix}{key}.")
            elif b[key] == value:
                out.append(prefix + key)
        return out

    assert unchanged(base, profile) == []
    assert "model.svd_gradient_floor=1.0e-06" in profile_overrides(base, profile)
    with pytest.raises(ParamsError, match=r"paper.yaml: model.embed_dimm: not a key of the base params file"):
        apply_profile(base, {"model": {"embed_dimm": 8}}, "paper.yaml")


def test_a_stage_whose_section_is_missing_says_so_in_one_line_and_exits_2(tmp_path, repo_root):
    import subprocess
    import sys
    params = yaml.safe_load((repo_root / "params.yaml").read_text())
    del params["split"]
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    result = subprocess.run([sys.executable, "-m", "pipeline.stages.split", "--params", str(path), "--index",
                             str(tmp_path / "index.parquet"), "--out", str(tmp_path / "split.json")], capture_output=True,
                            text=True, cwd=repo_root, timeout=120)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines == [f"error: {path}: section split: missing (this stage reads it; see params.yaml)"], result.stderr


def test_overrides_are_the_inverse_of_a_profiles_overrides_and_reject_unknown_keys(repo_root):
    from pipeline.params import apply_overrides
    base = yaml.safe_load((repo_root / "params.yaml").read_text())
    profile = yaml.safe_load((repo_root / "profiles" / "paper.yaml").read_text())
    assert apply_overrides(base, profile_overrides(base, profile)) == apply_profile(base, profile)
    changed = apply_overrides(base, ["meshes.appearance={parts: 0.5, plain: 0.5}", "train.lr=3e-4"])
    # a mapping merges into the base's (as a profile's does): the modes not named keep their weights
    assert changed["meshes"]["appearance"] == {**base["meshes"]["appearance"], "parts": 0.5, "plain": 0.5}
    assert changed["train"]["lr"] == 3e-4
    assert base["train"]["lr"] != 3e-4  # the base is not changed in place
    with pytest.raises(ParamsError, match=r"-S: train.lrr: not a key"):
        apply_overrides(base, ["train.lrr=1"])
    with pytest.raises(ParamsError, match="expected key.sub=value"):
        apply_overrides(base, ["train.lr"])
    from pipeline.params import params_with_overrides
    assert params_with_overrides(["train.lr=3e-4"], repo_root / "params.yaml").train.lr == 3e-4
    with pytest.raises(ParamsError, match=r"with -S: train.lr: -1.0 is below the minimum"):
        params_with_overrides(["train.lr=-1"], repo_root / "params.yaml")


def test_a_training_family_the_split_could_hold_out_is_refused(repo_root):
    """A family the procedural set builds (assemblies, shape families) must be train-only: otherwise the split
    may draw it as an unseen test category, and the test would measure blobs instead of the real categories."""
    base = yaml.safe_load((repo_root / "params.yaml").read_text())
    loose = apply_profile(base, {"split": {"train_only_categories": ["assembly", "blob"]}})
    with pytest.raises(ParamsError, match=r"vessel \(300 objects\), solid \(200 objects\).*train_only_categories"):
        parse_params(loose)
    # a family without objects, or one named as a test category on purpose, is fine
    parse_params(apply_profile(loose, {"meshes": {"shape_families": {"vessel": 0, "solid": 0}}}))
    parse_params(apply_profile(loose, {"split": {"test_categories": ["vessel", "solid"]}}))
    # a set of the user's own meshes has no procedural families to check
    parse_params(apply_profile(loose, {"meshes": {"source": "my_meshes/"}}))
    assert parse_params(base).meshes.training_families() == {"assembly": 2200, "blob": 300, "vessel": 300, "solid": 200}
