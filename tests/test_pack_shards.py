"""pack: byte-identical shards, manifest, corruption detection, lossless crops, backgrounds, the stage."""
import hashlib
import json
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pytest
import torch
import yaml

from pipeline.pairs import augment
from pipeline.stages import pack as pack_stage
from pipeline.pairs.loader import PairDataset
from pipeline.pairs.shards import SHARD_SCHEMA_VERSION, ShardError, decode_view, encode_rgba, open_table, read_manifest, verify_split
from pipeline.params import PackConfig
from sacpose.preprocess import prepare_view
from tests.synthetic_views import build_packed, input_views


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    return build_packed(tmp_path_factory.mktemp("packed"))


def digests(shards_dir):
    return {p.relative_to(shards_dir).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(shards_dir.rglob("*")) if p.is_file()}


def copy_split(packed, tmp_path, name="test"):
    target = tmp_path / name
    shutil.copytree(packed["shards"] / name, target)
    return target, json.loads((target / "manifest.json").read_text())


def test_same_inputs_give_byte_identical_shards(packed, tmp_path):
    shutil.copytree(packed["views"], tmp_path / "views")
    again = build_packed(tmp_path)
    first, second = digests(packed["shards"]), digests(again["shards"])
    assert first == second and len(first) >= 9  # 3 manifests + views/pairs files
    reseeded = build_packed(tmp_path, PackConfig(train_pairs_per_object=10, eval_pairs_per_object=8, seed=5))
    assert digests(reseeded["shards"])["test/manifest.json"] != first["test/manifest.json"]


def test_manifest_lists_every_file_with_rows_and_sha256(packed):
    for name in ("train", "val", "test"):
        manifest = verify_split(packed["shards"] / name)
        assert manifest["split"] == name and manifest["schema_version"] == SHARD_SCHEMA_VERSION
        assert manifest["split_digest"] == json.loads(packed["split"].read_text())["digest"]
        for shard in manifest["shards"]:
            for kind in ("views", "pairs"):
                path = packed["shards"] / name / shard[kind]["file"]
                assert hashlib.sha256(path.read_bytes()).hexdigest() == shard[kind]["sha256"]
                assert path.stat().st_size == shard[kind]["bytes"]
        assert sum(s["pairs"]["rows"] for s in manifest["shards"]) == manifest["counts"]["pairs"]


def test_small_shard_size_splits_by_whole_objects(packed, tmp_path):
    shutil.copytree(packed["views"], tmp_path / "views")
    small = build_packed(tmp_path, PackConfig(train_pairs_per_object=10, eval_pairs_per_object=8, shard_mb=0.02))
    manifest = read_manifest(small["shards"] / "train")
    assert manifest["counts"]["shards"] > 1
    objects_per_shard = []
    for shard in manifest["shards"]:
        views = open_table(small["shards"] / "train", shard["views"], "views")
        pairs = open_table(small["shards"] / "train", shard["pairs"], "pairs")
        objects = set(views.column("object_id").to_pylist())
        assert set(pairs.column("object_id").to_pylist()) == objects
        assert max(pairs.column("query").to_pylist() + pairs.column("ref").to_pylist()) < views.num_rows
        keys = list(zip(views.column("object_id").to_pylist(), views.column("view").to_pylist()))
        assert len(keys) == len(set(keys))  # each view stored once per shard
        objects_per_shard.append(objects)
    assert all(not a & b for i, a in enumerate(objects_per_shard) for b in objects_per_shard[i + 1:])
    assert len(PairDataset(small["shards"] / "train", 32)) == manifest["counts"]["pairs"]


def test_flipped_byte_is_detected_and_names_the_shard(packed, tmp_path):
    split_dir, manifest = copy_split(packed, tmp_path)
    name = manifest["shards"][0]["views"]["file"]
    data = bytearray((split_dir / name).read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside some image: only the checksum can tell
    (split_dir / name).write_bytes(bytes(data))
    with pytest.raises(ShardError, match=f"{name}: shard sha256 does not match the manifest"):
        verify_split(split_dir)
    with pytest.raises(ShardError, match=name):
        PairDataset(split_dir, 32)


def test_truncated_shard_is_detected_even_without_hashing(packed, tmp_path):
    split_dir, manifest = copy_split(packed, tmp_path)
    name = manifest["shards"][0]["pairs"]["file"]
    data = (split_dir / name).read_bytes()
    (split_dir / name).write_bytes(data[: len(data) - 100])
    with pytest.raises(ShardError, match=f"{name}: shard is .* bytes, the manifest says"):
        PairDataset(split_dir, 32, verify=False)
    (split_dir / name).unlink()
    with pytest.raises(ShardError, match=f"{name}: shard listed in the manifest is missing"):
        PairDataset(split_dir, 32, verify=False)


def test_foreign_schema_is_detected_and_names_the_shard(packed, tmp_path):
    split_dir, manifest = copy_split(packed, tmp_path)
    entry = manifest["shards"][0]["pairs"]
    path = split_dir / entry["file"]
    table = pa.ipc.open_file(pa.BufferReader(path.read_bytes())).read_all()  # not mapped: rewritten below
    table = table.drop_columns(["ref_bg_seed"]).replace_schema_metadata(None)  # an older/other layout
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table)
    entry["bytes"] = path.stat().st_size
    entry["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()  # checksum consistent, schema not
    (split_dir / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ShardError, match=f"{entry['file']}: schema does not match the pairs schema"):
        verify_split(split_dir)
    manifest["schema_version"] = 99
    (split_dir / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ShardError, match="schema_version 99"):
        PairDataset(split_dir, 32)


def test_stored_crops_are_lossless(packed):
    """The loader's sample equals preprocessing the full render: cropping at pack time loses nothing."""
    source = input_views(packed["views"])
    dataset = PairDataset(packed["shards"] / "test", 48)
    for index in (0, 5):
        sample = dataset[index]
        p_query, p_ref = dataset.perturbations(index)
        for side, perturbation in (("query", p_query), ("ref", p_ref)):
            view = int(dataset.pairs[side][index])
            record = source[(sample["object_id"], int(_view_number(dataset, view)))]
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(record["rgb_png"], np.uint8), cv2.IMREAD_COLOR),
                               cv2.COLOR_BGR2RGB)
            mask = cv2.imdecode(np.frombuffer(record["mask_png"], np.uint8), cv2.IMREAD_GRAYSCALE)
            background = augment.make_background(perturbation.bg_kind, perturbation.bg_seed, 48)
            image, image_mask, _ = prepare_view(np.dstack([rgb, mask]), 48, theta_deg=perturbation.theta_deg,
                                                background=background, uint8=True)
            assert np.array_equal(sample[side].numpy(), image.numpy())
            assert np.array_equal(sample[f"{side}_mask"].numpy(), image_mask.numpy())


@pytest.mark.parametrize("seed", range(6))
def test_the_stored_box_is_the_tightest_one_over_every_nonblack_or_mask_pixel(seed):
    """A few scattered pixels, each non-zero in one channel only, or in the mask only: the stored crop,
    pasted back at (x0, y0) on black, is the image; its box is the bounding box of those pixels."""
    from pipeline.pairs.shards import encode_view
    rng = np.random.default_rng(seed)
    rgb, mask = np.zeros((40, 56, 3), np.uint8), np.zeros((40, 56), np.uint8)
    points = [(int(rng.integers(40)), int(rng.integers(56))) for _ in range(4)]
    for k, (y, x) in enumerate(points):
        if k == 3:
            mask[y, x] = 255
        else:
            rgb[y, x, int(rng.integers(3))] = int(rng.integers(1, 256))
    png = lambda a: cv2.imencode(".png", a)[1].tobytes()  # noqa: E731
    stored, x0, y0, area, _ = encode_view(png(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), png(mask), "lz4")
    crop = decode_view(stored)
    ys, xs = [p[0] for p in points], [p[1] for p in points]
    assert (x0, y0, crop.shape[1], crop.shape[0]) == (min(xs), min(ys), max(xs) - min(xs) + 1, max(ys) - min(ys) + 1)
    pasted = np.zeros((40, 56, 4), np.uint8)
    pasted[y0:y0 + crop.shape[0], x0:x0 + crop.shape[1]] = crop
    assert np.array_equal(pasted[..., :3], rgb) and np.array_equal(pasted[..., 3], mask) and area == 1


def _view_number(dataset, view):
    table = open_table(dataset.split_dir, dataset.shards[dataset.view_shard[view]], "views")
    return table.column("view")[int(dataset.view_row[view])].as_py()


def test_user_backgrounds_are_stored_and_used(packed, tmp_path):
    folder = tmp_path / "bg"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(folder / f"img{i}.png"), rng.integers(0, 256, (300 + 10 * i, 400, 3), dtype=np.uint8))
    shutil.copytree(packed["views"], tmp_path / "views")
    config = PackConfig(train_pairs_per_object=4, eval_pairs_per_object=4, background_dir=str(folder))
    out = build_packed(tmp_path, config)
    manifest = verify_split(out["shards"] / "test")
    assert manifest["backgrounds"]["rows"] == 3
    dataset = PairDataset(out["shards"] / "test", 32)
    assert {dataset.perturbations(i)[1].bg_kind for i in range(len(dataset))} == {augment.IMAGE}
    sample = dataset[0]
    assert sample["query"][:, 0, 0].sum() > 0  # the padding shows the user's image, not black
    assert verify_split(out["shards"] / "train")["backgrounds"] is None  # unseen in training
    train = PairDataset(out["shards"] / "train", 32, background_p=1.0)
    assert {train.perturbations(i)[0].bg_kind for i in range(20)} <= set(augment.SYNTHETIC_KINDS)
    with pytest.raises(pack_stage.PackError, match="is not a folder"):
        build_packed(tmp_path, PackConfig(background_dir=str(tmp_path / "nope")))


def test_stage_entry_point(packed, tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"pack": {"train_pairs_per_object": 10, "eval_pairs_per_object": 8}}))
    out = tmp_path / "shards"
    argv = ["--params", str(params), "--views", str(packed["views"]), "--split", str(packed["split"]),
            "--out", str(out)]
    assert pack_stage.main(argv) == 0
    assert digests(out) == digests(packed["shards"])
    assert pack_stage.main(argv[:-1] + [str(out)]) == 0 and digests(out) == digests(packed["shards"])  # rerun
    assert not list(out.glob(".*tmp*"))
    assert pack_stage.main(["--params", str(params), "--views", str(tmp_path / "none"), "--split",
                            str(packed["split"]), "--out", str(out)]) == 2


def test_input_view_shard_not_matching_the_render_manifest_is_an_error(packed, tmp_path):
    shutil.copytree(packed["views"], tmp_path / "views")
    victim = sorted((tmp_path / "views").glob("views-*.arrow"))[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 1
    victim.write_bytes(bytes(data))
    with pytest.raises(pack_stage.PackError, match=f"{victim.name}: view shard missing or not matching"):
        build_packed(tmp_path)


@pytest.mark.parametrize("codec", ["lz4", "png"])
def test_view_codecs_round_trip_and_reject_garbage(codec):
    rgba = np.random.default_rng(0).integers(0, 256, (13, 21, 4), dtype=np.uint8)
    data = encode_rgba(rgba, codec)
    assert np.array_equal(decode_view(np.frombuffer(data, np.uint8)), rgba)  # as the loader slices the map
    with pytest.raises(ValueError, match="LZ4|PNG"):
        decode_view(data[: len(data) // 2] if codec == "lz4" else b"garbage" + data[7:])


def test_png_codec_packs_the_same_pixels(packed, tmp_path):
    """pack.image_codec changes the bytes, never the samples."""
    png = build_packed(tmp_path / "png", PackConfig(train_pairs_per_object=10, eval_pairs_per_object=8, image_codec="png"))
    lz4, other = PairDataset(packed["shards"] / "test", 32), PairDataset(png["shards"] / "test", 32)
    assert lz4.view_bytes(0)[:4].tobytes() == b"RGBA" and other.view_bytes(0)[:4].tobytes() == b"\x89PNG"
    for index in range(4):
        assert torch.equal(lz4[index]["ref"], other[index]["ref"]) and torch.equal(lz4[index]["dR"], other[index]["dR"])


def test_shard_tables_built_from_joined_buffers_equal_arrows_own():
    from pipeline.pairs.shards import VIEWS_SCHEMA, table_from_columns
    rng = np.random.default_rng(0)
    n = 7
    columns = {"object_id": [f"o{i}" for i in range(n)], "category": ["c"] * n, "view": list(range(n)),
               "image_size": [256] * n, "x0": list(range(n)), "y0": [3] * n,
               "rgba": [rng.bytes(int(rng.integers(0, 5000))) for _ in range(n - 1)] + [b""],
               "R": [rng.normal(size=9).tolist() for _ in range(n)], "K": [[1.0] * 9] * n, "cam_pos": [[0.0] * 3] * n,
               "mask_area": [5] * n, "outline": [[0, 1, 2, 3]] * n, "depth": [b""] * (n - 1) + [b"\x00\x01"]}
    ours = table_from_columns(columns, VIEWS_SCHEMA)
    assert ours.schema == VIEWS_SCHEMA and ours.equals(pa.table(columns, schema=VIEWS_SCHEMA))
    assert ours.column("rgba").to_pylist() == columns["rgba"]
