"""BOP format: the project's renders written as a BOP dataset read back with their exact poses, and
bad folders as errors naming the file or as counted skips."""
from __future__ import annotations

import json
import logging
import shutil

import cv2
import numpy as np
import pytest

from pipeline.formats.bop import BopError, object_label, read_bop, resolve_object_ids
from pipeline.formats.real_export import export_bop
from tests.real_fixtures import intrinsics, rendered, rotation  # noqa: F401 - rendered is a fixture


@pytest.fixture(scope="module")
def bop(rendered, tmp_path_factory):
    root = tmp_path_factory.mktemp("bop") / "lm"
    ids = export_bop(rendered["views"], root, meshes=rendered["meshes"])
    return {"root": root, "ids": ids, **rendered}


@pytest.fixture
def broken(bop, tmp_path):
    """A copy of the fixture to damage."""
    root = tmp_path / "lm"
    shutil.copytree(bop["root"], root)
    return root


def test_reader_returns_every_rendered_pose_intrinsics_and_mask(bop):
    read = read_bop(bop["root"], "test")
    by_id = {v: k for k, v in bop["ids"].items()}
    assert len(read.instances) == len(bop["records"]) == 24 and not read.skipped
    for inst in read.instances:
        record = bop["records"][(by_id[inst.obj_id], inst.image_id)]
        R = rotation(record)
        assert np.abs(inst.R - R).max() < 1e-6
        assert np.abs(inst.K - intrinsics(record)).max() < 1e-9
        assert np.allclose(inst.t_mm, -R @ np.asarray(record["cam_pos"]) * 1000.0)
        mask = cv2.imread(str(inst.mask_path), cv2.IMREAD_GRAYSCALE) > 127
        rendered_mask = cv2.imdecode(np.frombuffer(record["mask_png"], np.uint8), cv2.IMREAD_GRAYSCALE) > 127
        assert np.array_equal(mask, rendered_mask)
        rows, cols = np.nonzero(rendered_mask)
        box = (cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
        assert inst.bbox_obj == inst.bbox_visib == box
        assert inst.rgb_path.is_file()


def test_models_are_written_in_millimetres(bop):
    info = json.loads((bop["root"] / "models" / "models_info.json").read_text())
    assert sorted(info) == ["1", "2", "3"]
    for entry in info.values():
        sizes = [entry[f"size_{a}"] for a in "xyz"]
        assert max(sizes) == pytest.approx(1000.0, rel=1e-6)  # longest side 1 unit = 1000 mm
        assert max(sizes) < entry["diameter"] <= np.linalg.norm(sizes) + 1e-6
    assert all((bop["root"] / "models" / f"obj_{i:06d}.ply").is_file() for i in (1, 2, 3))


def test_object_filter_and_names():
    assert resolve_object_ids(["cat", "benchvise", "cam", "driller", "duck"]) == [6, 2, 4, 8, 9]
    assert resolve_object_ids(["12"]) == [12] and resolve_object_ids(["holepuncher"]) == [12]
    assert object_label("cat") == "cat" and object_label("6") == "obj_000006"
    with pytest.raises(BopError, match="'kettle'"):
        resolve_object_ids(["kettle"])


def test_read_only_the_requested_objects(bop):
    read = read_bop(bop["root"], "test", [2])
    assert {i.obj_id for i in read.instances} == {2} and len(read.instances) == 8


def test_missing_scene_gt_is_an_error_naming_the_file(broken):
    (broken / "test" / "000002" / "scene_gt.json").unlink()
    with pytest.raises(BopError, match=r"000002/scene_gt\.json: missing"):
        read_bop(broken, "test")


def test_object_without_images_is_an_error_naming_it(broken):
    with pytest.raises(BopError, match=r"object 7 has no usable image.*objects annotated: 1, 2, 3"):
        read_bop(broken, "test", [1, 7])


def test_missing_mask_is_a_counted_skip_naming_the_file(broken, caplog):
    (broken / "test" / "000003" / "mask_visib" / "000005_000000.png").unlink()
    (broken / "test" / "000003" / "mask_visib" / "000006_000000.png").unlink()
    with caplog.at_level(logging.WARNING, logger="pipeline.formats.bop"):
        read = read_bop(broken, "test")
    assert len(read.instances) == 22 and read.skipped == {"missing_mask": 2}
    assert "000003/mask_visib/000005_000000.png: file not found" in caplog.text
    assert (3, 5) not in {(i.obj_id, i.image_id) for i in read.instances}


def test_every_mask_missing_makes_the_object_an_error(broken):
    shutil.rmtree(broken / "test" / "000001" / "mask_visib")
    with pytest.raises(BopError, match=r"object 1 .*missing_mask.: 8"):
        read_bop(broken, "test", [1, 2])


def test_singular_intrinsics_are_an_error_naming_the_file(broken):
    path = broken / "test" / "000001" / "scene_camera.json"
    cameras = json.loads(path.read_text())
    f, c = cameras["3"]["cam_K"][0], cameras["3"]["cam_K"][2]
    cameras["3"]["cam_K"] = [f, 0.0, c, 2 * f, 0.0, 2 * c, 0.0, 0.0, 1.0]  # rank 2
    path.write_text(json.dumps(cameras))
    with pytest.raises(BopError, match=r"000001/scene_camera\.json: image 3: cam_K .* not invertible"):
        read_bop(broken, "test")


def test_a_matrix_that_is_no_rotation_is_an_error(broken):
    path = broken / "test" / "000002" / "scene_gt.json"
    gts = json.loads(path.read_text())
    gts["4"][0]["cam_R_m2c"] = (2 * np.eye(3)).reshape(-1).tolist()
    path.write_text(json.dumps(gts))
    with pytest.raises(BopError, match=r"000002/scene_gt\.json: image 4: cam_R_m2c is not a rotation"):
        read_bop(broken, "test")


def test_missing_split_folder_is_an_error(bop):
    with pytest.raises(BopError, match=r"lm/train: no such folder"):
        read_bop(bop["root"], "train")


def test_a_malformed_entry_is_an_error_naming_scene_and_image(broken):
    path = broken / "test" / "000003" / "scene_gt_info.json"
    infos = json.loads(path.read_text())
    del infos["2"][0]["bbox_obj"]
    path.write_text(json.dumps(infos))
    with pytest.raises(BopError, match=r"000003: image 2 instance 0: malformed .*KeyError: 'bbox_obj'"):
        read_bop(broken, "test")
