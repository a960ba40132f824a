"""`python -m sacpose.predict` on rendered PNG files, and its errors."""
import json
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from pipeline.config import to_mapping
from pipeline.meshsets.procedural import make_object
from render import RenderConfig, make_renderer
from render.camera import Camera, intrinsics, look_at
from render.lighting import sample_lighting
from sacpose.checkpoint import FORMAT_VERSION, CheckpointError, load_model, save_model
from sacpose.model import SACPose
from sacpose.predict import main as predict_main, predict, read_rgba
from tests.tiny import TINY_LOSS, TINY_MODEL, tiny_params_sections

TINY = TINY_MODEL


def _camera(position, size=96):
    R = look_at(np.asarray(position, dtype=float))
    return Camera(K=intrinsics(size, 49.1), R=R, t=-R @ np.asarray(position, dtype=float), image_size=size)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    cameras = [_camera([1.4, -1.1, 0.7]), _camera([1.7, -0.2, 0.9])]
    with make_renderer(RenderConfig(image_size=96)) as renderer:
        views = renderer.render(make_object("mug", 0, "mug_0000"), cameras, sample_lighting(np.random.default_rng(0)))
    for name, view in zip(("query", "ref"), views):
        rgba = np.dstack([view.rgb, view.mask.astype(np.uint8) * 255])
        cv2.imwrite(str(root / f"{name}.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
        cv2.imwrite(str(root / f"{name}_rgb.jpg"), cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / f"{name}_mask.png"), view.mask.astype(np.uint8) * 255)
    torch.manual_seed(0)
    save_model(root / "model.pt", SACPose(TINY, TINY_LOSS), tiny_params_sections(), code_version="test")
    return root, cameras[1].R @ cameras[0].R.T


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "sacpose.predict", *map(str, args)], capture_output=True, text=True)


def _main(capsys, *args) -> tuple[int, str]:
    """The CLI's exit status and stderr, in this process (the command line itself: test_cli_json_...)."""
    status = predict_main([str(a) for a in args])
    return status, capsys.readouterr().err


def test_cli_json_matches_the_model_in_python(files):
    root, _ = files
    result = _cli("--model", root / "model.pt", "--query", root / "query.png", "--ref", root / "ref.png",
                  "--json", "--out", root / "overlay.png")
    assert result.returncode == 0, result.stderr
    printed = json.loads(result.stdout)
    model, meta = load_model(root / "model.pt")
    expected = predict(model, read_rgba(root / "query.png"), read_rgba(root / "ref.png"))
    assert np.allclose(printed["dR"], expected.dR, atol=1e-6)
    assert np.isclose(printed["confidence"], expected.confidence)
    R = np.asarray(printed["dR"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.isclose(np.linalg.det(R), 1.0, atol=1e-5)
    w, x, y, z = printed["quaternion_wxyz"]
    assert np.isclose(np.degrees(2 * np.arccos(min(1.0, abs(w)))), printed["angle_deg"], atol=1e-3)
    assert cv2.imread(str(root / "overlay.png")).shape == (224, 448, 3)
    assert meta["code_version"] == "test"


def test_mask_file_gives_the_same_input_as_alpha(files):
    root, _ = files
    from_alpha = read_rgba(root / "query.png")
    from_file = read_rgba(root / "query_rgb.jpg", root / "query_mask.png")
    assert np.array_equal(from_alpha[..., 3], from_file[..., 3])


def test_batch_mode_writes_a_csv(files, tmp_path):
    root, _ = files
    pairs = root / "pairs.csv"
    pairs.write_text("query,ref\nquery.png,ref.png\nref.png,query.png\n")
    out = tmp_path / "results.csv"
    result = _cli("--model", root / "model.pt", "--pairs", pairs, "--out", out)
    assert result.returncode == 0, result.stderr
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("query,ref,dR00")


@pytest.mark.parametrize("make_args, message", [
    (lambda r, t: ["--query", r / "missing.png", "--ref", r / "ref.png"], "missing.png: file not found"),
    (lambda r, t: ["--query", t / "garbage.png", "--ref", r / "ref.png"], "garbage.png: not a decodable image"),
    (lambda r, t: ["--query", r / "query_rgb.jpg", "--query-mask", t / "small.png", "--ref", r / "ref.png"],
     "small.png: mask is 10x10, image"),
    (lambda r, t: ["--query", r / "query_rgb.jpg", "--query-mask", t / "empty.png", "--ref", r / "ref.png"],
     "empty.png: the mask has no foreground pixel"),
])
def test_bad_inputs_name_the_file_and_the_problem(files, tmp_path, make_args, message, capsys):
    root, _ = files
    (tmp_path / "garbage.png").write_bytes(b"\x89PNG not really")
    cv2.imwrite(str(tmp_path / "small.png"), np.full((10, 10), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "empty.png"), np.zeros((96, 96), np.uint8))
    status, stderr = _main(capsys, "--model", root / "model.pt", *make_args(root, tmp_path))
    assert status == 2 and message in stderr


def test_model_file_of_another_version_is_refused(files, tmp_path, capsys):
    root, _ = files
    state = torch.load(root / "model.pt", weights_only=False)
    state["version"] = FORMAT_VERSION + 1
    torch.save(state, tmp_path / "future.pt")
    status, stderr = _main(capsys, "--model", tmp_path / "future.pt", "--query", root / "query.png", "--ref", root / "ref.png")
    assert status == 2
    assert f"format version {FORMAT_VERSION + 1}, this code reads version {FORMAT_VERSION}" in stderr


def test_canonical_model_is_equivariant_to_an_inplane_turn_of_the_reference(files):
    """With canonical_inplane the prediction follows a turn of the reference by construction:
    turning the reference counter-clockwise by theta changes dR to Rz(-theta) dR."""
    from dataclasses import replace

    from sacpose.geometry import angular_error_deg
    from sacpose.image_geometry import rotation_about, warp
    from sacpose.preprocess import canonical_turn_deg, fold_inplane

    root, _ = files
    torch.manual_seed(0)
    model = SACPose(replace(TINY, canonical_inplane=True), TINY_LOSS).eval()
    query, ref = read_rgba(root / "query.png"), read_rgba(root / "ref.png")
    base = predict(model, query, ref).dR

    def error(a, b):
        return float(angular_error_deg(torch.from_numpy(a), torch.from_numpy(b)))

    def errors(thetas):
        out = []
        for theta in thetas:
            turned = warp(ref, rotation_about(theta, (48.0, 48.0)), 96)  # about the principal point
            left = (theta + canonical_turn_deg(turned) - canonical_turn_deg(ref) + 180.0) % 360.0 - 180.0
            assert abs(left) < 3.0, (theta, left)  # the canonical turn undoes the turn, up to resampling
            out.append(error(fold_inplane(np.eye(3), theta) @ base, predict(model, query, turned).dR))
        return out

    # quarter turns move whole pixels, so the canonical turn sees the same shading: what is left is
    # resampling the 32 px input twice instead of once
    assert max(errors((90.0, -90.0, 180.0))) < 5.0
    # other turns resample the reference first, which moves its canonical turn by up to about 2 deg (the
    # shading gradient of a 96 px render), and an untrained model's answer by up to about 11; a turn not
    # undone would leave the whole theta (35 deg or more)
    assert max(errors((35.0, -120.0, 170.0))) < 15.0


def test_model_file_from_before_match_grid_loads_as_the_token_grid_model(tmp_path):
    """Files written before `model.match_grid` existed matched between the tokens: they must load
    as that model although the field's default is now the stem's finer cells."""
    cfg = replace(TINY_MODEL, image_size=64, patch_embed="conv", points="match", keypoints="dense", match_grid=0)
    model = SACPose(cfg, TINY_LOSS)
    sections = {"model": {**to_mapping(cfg), "matcher": "dual_softmax"}, "loss": to_mapping(TINY_LOSS)}
    for later in ("match_grid", "svd_centre", "fine_depth"):
        del sections["model"][later]  # as an older file stores it
    save_model(tmp_path / "old.pt", model, sections)
    loaded, _ = load_model(as_version_1(tmp_path / "old.pt"))
    assert loaded.cfg.match_grid == 0 and loaded.fine is None and loaded.cfg.svd_centre is False
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))


def test_model_file_from_before_mask_input_loads_as_the_rgb_model(tmp_path):
    """A version-2 file written before `model.mask_input` existed has no such key: its network read RGB alone
    (three input channels), although the field's default is now the mask channel too."""
    cfg = replace(TINY_MODEL, image_size=64, patch_embed="conv", points="match", keypoints="dense", match_grid=8)
    torch.manual_seed(0)
    model = SACPose(cfg, TINY_LOSS)
    sections = {"model": to_mapping(cfg), "loss": to_mapping(TINY_LOSS)}
    del sections["model"]["mask_input"]  # as a file of the previous default stores it
    save_model(tmp_path / "rgb.pt", model, sections)
    loaded, meta = load_model(tmp_path / "rgb.pt")
    assert meta["version"] == 2 and loaded.cfg.mask_input is False and loaded.cfg == cfg
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
    with_mask = replace(cfg, mask_input=True)  # the new default's file stores the key and loads as written
    save_model(tmp_path / "mask.pt", SACPose(with_mask, TINY_LOSS), {"model": to_mapping(with_mask),
                                                                     "loss": to_mapping(TINY_LOSS)})
    assert load_model(tmp_path / "mask.pt")[0].backbone.patch_embed.stem[0].weight.shape[1] == 4


# The match model of the CPU default at the tiny sizes, and the removed options (docs/decisions.md) as a
# file written before their removal stores them, at the values this code builds.
MATCH = replace(TINY_MODEL, image_size=64, patch_embed="conv", points="match", keypoints="dense", match_grid=8)
REMOVED_AS_BUILT = {"model": {"matcher": "dual_softmax", "sinkhorn_iters": 10, "match_context": False, "refine_grid": 0,
                              "refine_dim": 64, "refine_window": 4},
                    "loss": {"matchability_weight": 0.0, "match_sigma": 0.0}}


def as_version_1(path):
    """Mark a model file as written by format version 1 (fields could be absent then)."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    torch.save({**state, "version": 1}, path)
    return path


def _file_with(tmp_path, model, cfg, removed: dict, name: str = "older.pt"):
    sections = {"model": {**to_mapping(cfg), **removed.get("model", {})},
                "loss": {**to_mapping(TINY_LOSS), **removed.get("loss", {})}}
    for key in removed.get("absent", ()):
        del sections["model"][key]
    save_model(tmp_path / name, model, sections)
    return as_version_1(tmp_path / name)


def test_a_model_file_this_code_writes_loads_for_every_head(tmp_path):
    """Version 2 stores every field: the default's matching head loads although the file has no
    (removed) matcher key, which a version-1 file's absence would read as the row softmax."""
    for name, cfg in (("match", MATCH), ("ray", TINY_MODEL)):
        torch.manual_seed(0)
        model = SACPose(cfg, TINY_LOSS)
        save_model(tmp_path / f"{name}.pt", model, {"model": to_mapping(cfg), "loss": to_mapping(TINY_LOSS)})
        loaded, meta = load_model(tmp_path / f"{name}.pt")
        assert meta["version"] == FORMAT_VERSION and loaded.cfg == cfg
        assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))


def test_model_file_with_removed_options_at_the_built_values_loads_and_answers_as_before(tmp_path):
    torch.manual_seed(0)
    model = SACPose(MATCH, TINY_LOSS).eval()
    loaded, meta = load_model(_file_with(tmp_path, model, MATCH, REMOVED_AS_BUILT))
    assert loaded.cfg == MATCH and meta["params"]["model"]["matcher"] == "dual_softmax"
    g = torch.Generator().manual_seed(1)
    query, ref = torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 3, 64, 64, generator=g)
    for views in ("given", "mirror_swap"):
        want, got = model.estimate(query, ref, views), loaded.estimate(query, ref, views)
        assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)


def test_ray_model_file_without_a_matcher_loads(tmp_path):
    """The matcher only chose how the matching head matched: a ray model (the paper's) had none, so a
    file from before `model.matcher` existed holds a model this code builds."""
    torch.manual_seed(0)
    model = SACPose(TINY_MODEL, TINY_LOSS)
    loaded, _ = load_model(_file_with(tmp_path, model, TINY_MODEL, {"absent": ()}))
    assert loaded.cfg == TINY_MODEL
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))


@pytest.mark.parametrize("removed, key, value", [
    ({"model": {"matcher": "sinkhorn"}}, "model.matcher", "'sinkhorn'"),
    ({"model": {"matcher": "softmax"}}, "model.matcher", "'softmax'"),
    ({"absent": ("matcher",)}, "model.matcher", "'softmax'"),  # a file from before the key: the row softmax
    ({"model": {"match_context": True}}, "model.match_context", "True"),
    ({"model": {"refine_grid": 16}}, "model.refine_grid", "16"),
    ({"loss": {"matchability_weight": 1.0}}, "loss.matchability_weight", "1.0"),
    ({"loss": {"match_sigma": 0.08}}, "loss.match_sigma", "0.08"),
    ({"model": {"points": "object"}}, "model.points", "'object'"),
])
def test_model_file_with_a_removed_option_in_use_is_refused_naming_it(tmp_path, removed, key, value):
    model = SACPose(MATCH, TINY_LOSS)
    removed = {**removed, "model": {**REMOVED_AS_BUILT["model"], **removed.get("model", {})},
               "loss": {**REMOVED_AS_BUILT["loss"], **removed.get("loss", {})}}
    path = _file_with(tmp_path, model, MATCH, removed)
    with pytest.raises(CheckpointError) as err:
        load_model(path)
    message = str(err.value)
    assert str(path) in message and f"{key} is " in message and value in message, message
    assert "removed" in message and "docs/decisions.md" in message, message
