"""The loader: batch contract, dR after folding, per-epoch augmentation, workers, DDP partitioning."""
import os
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from pipeline.pairs.loader import PairDataset, PairSampler, make_loader
from tests.synthetic_views import build_packed, input_views

S = 32


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    return build_packed(tmp_path_factory.mktemp("packed"))


def turned_R(R, theta_deg):
    """R of the image turned counter-clockwise on screen by theta, written out: a camera point
    (x, y, z) of the turned image is (c x + s y, -s x + c y, z) (image y points down)."""
    c, s = np.cos(np.deg2rad(theta_deg)), np.sin(np.deg2rad(theta_deg))
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ R


def view_R(dataset, source, index, side):
    """The render's stored R of one side of pair ``index``."""
    return np.reshape(source[(dataset.pairs["object_id"][index], int(dataset.pairs[f"{side}_view"][index]))]["R"],
                      (3, 3))


def test_sample_is_the_model_batch_contract(packed):
    dataset = PairDataset(packed["shards"] / "test", S)
    sample = dataset[3]
    assert set(sample) == {"query", "ref", "query_mask", "ref_mask", "dR", "pair_id", "object_id", "category",
                           "query_canonical_deg", "ref_canonical_deg"}
    for key, shape in (("query", (3, S, S)), ("ref", (3, S, S)), ("query_mask", (1, S, S)),
                       ("ref_mask", (1, S, S)), ("dR", (3, 3))):
        dtype = torch.float32 if key == "dR" else torch.uint8  # images: the model converts on its device
        assert sample[key].dtype == dtype and tuple(sample[key].shape) == shape, key
    assert sample["query"].max() > 1  # 0..255, not [0, 1]
    assert set(torch.unique(sample["query_mask"]).tolist()) == {0, 1}
    dR = sample["dR"].double()
    assert torch.allclose(dR @ dR.T, torch.eye(3, dtype=torch.float64), atol=1e-6)
    assert isinstance(sample["pair_id"], int) and sample["category"] == "gamma"
    assert sample["object_id"].startswith("gamma_")


def test_eval_dR_folds_the_stored_reference_turn_into_the_view_rotations(packed):
    source = input_views(packed["views"])
    dataset = PairDataset(packed["shards"] / "test", S)
    turned = 0
    for index in range(len(dataset)):
        theta = float(dataset.pairs["ref_theta_deg"][index])
        R_q, R_r = view_R(dataset, source, index, "query"), view_R(dataset, source, index, "ref")
        expected = turned_R(R_r, theta) @ R_q.T  # reference image turned counter-clockwise by theta
        assert np.allclose(dataset[index]["dR"].numpy(), expected, atol=1e-6)
        turned += abs(theta) > 1
    assert turned > len(dataset) // 2


def test_training_augmentation_is_fresh_per_epoch_and_reproducible(packed):
    dataset = PairDataset(packed["shards"] / "train", S, seed=11)
    assert dataset.augment
    a, b = dataset[(0, 4)], dataset[(0, 4)]
    assert all(torch.equal(a[k], b[k]) for k in ("query", "ref", "dR"))
    draws = [dataset.perturbations(i, epoch) for epoch in range(6) for i in range(len(dataset))]
    turned = np.mean([q.theta_deg != 0 for q, _ in draws] + [r.theta_deg != 0 for _, r in draws])
    pasted = np.mean([q.bg_kind != 0 for q, _ in draws] + [r.bg_kind != 0 for _, r in draws])
    assert 0.4 < turned < 0.6 and 0.4 < pasted < 0.6
    per_epoch = [dataset.perturbations(4, epoch) for epoch in range(4)]
    assert len({p for p in per_epoch}) == 4
    dataset.set_epoch(3)
    assert torch.equal(dataset[4]["query"], dataset[(3, 4)]["query"])
    other_seed = PairDataset(packed["shards"] / "train", S, seed=12)
    assert other_seed.perturbations(4, 0) != dataset.perturbations(4, 0)
    # the label follows the augmentation: angle of dR vs the cameras' angle changes only by the turns
    source = input_views(packed["views"])
    for index in range(8):
        q, r = dataset.perturbations(index, 0)
        R_q, R_r = view_R(dataset, source, index, "query"), view_R(dataset, source, index, "ref")
        expected = turned_R(R_r, r.theta_deg) @ turned_R(R_q, q.theta_deg).T
        assert np.allclose(dataset[(0, index)]["dR"].numpy(), expected, atol=1e-6)


def test_residual_turn_turns_the_query_after_its_canonical_turn(packed):
    """train.augment_residual_turn_p: the query is turned again after the canonical turn, the label
    follows, the reference and every other draw stay as they were, and p = 0 changes nothing."""
    source = input_views(packed["views"])
    plain = PairDataset(packed["shards"] / "train", S, seed=11, canonical=True)
    residual = PairDataset(packed["shards"] / "train", S, seed=11, canonical=True, residual_turn_p=1.0,
                           residual_turn_deg=90.0)
    none = PairDataset(packed["shards"] / "train", S, seed=11, canonical=True, residual_turn_p=0.0)
    angles = []
    for index in range(8):
        (q0, r0), (q1, r1) = plain.perturbations(index, 0), residual.perturbations(index, 0)
        assert (q1.theta_deg, q1.bg_kind, q1.bg_seed, r1) == (q0.theta_deg, q0.bg_kind, q0.bg_seed, r0)
        assert q0.residual_deg == 0.0 and -90.0 <= q1.residual_deg <= 90.0
        angles.append(q1.residual_deg)
        a, b = plain[(0, index)], residual[(0, index)]
        assert torch.equal(a["ref"], b["ref"]) and torch.equal(a["dR"], none[(0, index)]["dR"])
        turn = q0.theta_deg + b["query_canonical_deg"] + q1.residual_deg
        expected = turned_R(view_R(residual, source, index, "ref"), r1.theta_deg + b["ref_canonical_deg"]) \
            @ turned_R(view_R(residual, source, index, "query"), turn).T
        assert np.allclose(b["dR"].numpy(), expected, atol=1e-6)
    assert np.std(angles) > 10  # drawn, not one fixed turn


def test_eval_samples_do_not_change_between_epochs(packed):
    dataset = PairDataset(packed["shards"] / "val", S)
    first = dataset[(0, 2)]
    later = dataset[(5, 2)]
    assert not dataset.augment and torch.equal(first["ref"], later["ref"]) and torch.equal(first["dR"], later["dR"])


@pytest.mark.parametrize("n, world", [(10, 2), (11, 2), (7, 3)])
def test_ddp_ranks_are_disjoint_and_complete_every_epoch(n, world):
    for epoch in range(3):
        parts = []
        for rank in range(world):
            sampler = PairSampler(n, shuffle=True, seed=4, rank=rank, world_size=world)
            sampler.set_epoch(epoch)
            keys = list(sampler)
            assert len(keys) == len(sampler) and all(e == epoch for e, _ in keys)
            parts.append([i for _, i in keys])
        flat = sum(parts, [])
        assert sorted(flat) == list(range(n))  # complete, each exactly once
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
    orders = []
    for epoch in range(2):
        sampler = PairSampler(n, seed=4, rank=0, world_size=1)
        sampler.set_epoch(epoch)
        orders.append([i for _, i in sampler])
    assert orders[0] != orders[1]
    with pytest.raises(ValueError, match="rank 2 is not in 0..1"):
        PairSampler(n, rank=2, world_size=2)


def test_two_rank_loaders_cover_the_split_once(packed):
    seen = []
    for rank in range(2):
        loader = make_loader(packed["shards"] / "train", S, batch_size=4, rank=rank, world_size=2)
        loader.sampler.set_epoch(1)
        seen.append([int(i) for batch in loader for i in batch["pair_id"]])
    assert not set(seen[0]) & set(seen[1])
    assert sorted(seen[0] + seen[1]) == list(range(len(PairDataset(packed["shards"] / "train", S))))


class _Probe(PairDataset):
    """Reports which process served a sample and which process's mapping it read from."""

    def __getitem__(self, key):
        sample = super().__getitem__(key)
        sample["pid"], sample["mapped_pid"] = os.getpid(), self._pid
        return sample


def test_dataloader_with_two_workers_matches_single_process(packed):
    dataset = _Probe(packed["shards"] / "train", S, seed=2)
    dataset[0]  # the parent maps the shards first: children must not reuse that mapping
    parent_pid = os.getpid()
    single = make_loader(packed["shards"] / "train", S, batch_size=5, workers=0, seed=2)
    sampler = PairSampler(len(dataset), seed=2)
    multi = DataLoader(dataset, batch_size=5, sampler=sampler, num_workers=2, persistent_workers=True,
                       multiprocessing_context="spawn")  # as make_loader does
    for epoch in (0, 1):
        single.sampler.set_epoch(epoch)
        sampler.set_epoch(epoch)
        a, b = list(single), list(multi)
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert torch.equal(x["query"], y["query"]) and torch.equal(x["dR"], y["dR"])
            assert x["object_id"] == y["object_id"]
        pids = {int(p) for batch in b for p in batch["pid"]}
        assert len(pids) == 2 and parent_pid not in pids
        assert all(torch.equal(batch["pid"], batch["mapped_pid"]) for batch in b)  # each worker its own map
    ids = sorted(int(i) for batch in b for i in batch["pair_id"])
    assert ids == list(range(len(dataset)))


def test_dataset_pickles_without_its_mappings(packed):
    dataset = PairDataset(packed["shards"] / "test", S)
    sample = dataset[1]
    clone = pickle.loads(pickle.dumps(dataset))
    assert clone._mapped is None and torch.equal(clone[1]["ref"], sample["ref"])


def test_unperturbed_sample_dR_is_the_stored_camera_dR(packed):
    source = input_views(packed["views"])
    dataset = PairDataset(packed["shards"] / "train", S, augment=False)
    for index in range(5):
        dR = dataset[index]["dR"].double().numpy()
        R_q, R_r = view_R(dataset, source, index, "query"), view_R(dataset, source, index, "ref")
        assert np.allclose(dR, R_r @ R_q.T, atol=1e-6)
        angle = np.degrees(np.arccos((np.trace(R_r @ R_q.T) - 1) / 2))  # of the rendered cameras
        assert np.isclose(angle, dataset.pairs["angle_deg"][index], atol=1e-3)


def test_canonical_samples_fold_the_canonical_turn_into_dR(packed):
    """canonical=True: each image is turned on to its canonical pose and dR follows the turned cameras."""
    import cv2

    from pipeline.pairs.augment import make_background
    from pipeline.pairs.shards import decode_view
    from sacpose.preprocess import canonical_turn_deg, prepare_view, unfold_turns

    source = input_views(packed["views"])
    plain = PairDataset(packed["shards"] / "test", 64)
    canonical = PairDataset(packed["shards"] / "test", 64, canonical=True)
    for index in range(6):
        sample, before = canonical[index], plain[index]
        turns = canonical.canonical_turns(index)
        assert (sample["query_canonical_deg"], sample["ref_canonical_deg"]) == pytest.approx(turns)
        assert before["query_canonical_deg"] == before["ref_canonical_deg"] == 0.0
        p_query, p_ref = canonical.perturbations(index)
        R_q = turned_R(view_R(canonical, source, index, "query"), p_query.theta_deg + turns[0])
        R_r = turned_R(view_R(canonical, source, index, "ref"), p_ref.theta_deg + turns[1])
        assert np.allclose(sample["dR"].double().numpy(), R_r @ R_q.T, atol=1e-6)
        # unfolding the canonical label gives back the label of the images as stored
        assert np.allclose(unfold_turns(sample["dR"].double().numpy(), *turns), before["dR"].double().numpy(),
                           atol=1e-6)
        assert np.allclose(before["dR"].double().numpy(), turned_R(view_R(canonical, source, index, "ref"), p_ref.theta_deg)
                           @ turned_R(view_R(canonical, source, index, "query"), p_query.theta_deg).T, atol=1e-6)
        # the image is the stored view turned by the same total angle the label folds in
        view = int(canonical.pairs["ref"][index])
        stored = decode_view(canonical.view_bytes(view))
        turned, _, _ = prepare_view(stored, 64, int(canonical.view_size[view]), p_ref.theta_deg + turns[1],
                                    make_background(p_ref.bg_kind, p_ref.bg_seed, 64),
                                    (canonical.view_x0[view], canonical.view_y0[view]),
                                    tuple(canonical.view_principal[view]), uint8=True)
        assert torch.equal(turned, sample["ref"])
        # and the canonical turn is measured on the image as given (as predict measures its input):
        # the full render rolled by the perturbation, built here with OpenCV on a padded canvas
        side, pad = int(canonical.view_size[view]), int(canonical.view_size[view])
        full = np.zeros((side + 2 * pad, side + 2 * pad, 4), np.uint8)
        x0, y0 = pad + int(canonical.view_x0[view]), pad + int(canonical.view_y0[view])
        full[y0:y0 + stored.shape[0], x0:x0 + stored.shape[1]] = stored
        cu, cv = np.asarray(canonical.view_principal[view]) + pad - 0.5  # OpenCV: pixel centres on integers
        rolled = cv2.warpAffine(full, cv2.getRotationMatrix2D((cu, cv), p_ref.theta_deg, 1.0), full.shape[1::-1])
        assert abs((canonical_turn_deg(rolled) - turns[1] + 180) % 360 - 180) < 0.5
        assert sample["ref_canonical_deg"] == turns[1]


def test_the_canonical_turn_is_measured_on_the_image_as_given(packed, monkeypatch):
    """Not on the stored view: its mask axis must have turned by the perturbation (as predict's input has)."""
    import cv2

    import pipeline.pairs.loader as loader_module
    from pipeline.pairs.shards import decode_view

    measured = []

    class Recording(type(loader_module.CANONICAL)):
        def turn_deg(self, rgba):
            measured.append(rgba)
            return super().turn_deg(rgba)

    monkeypatch.setattr(loader_module, "CANONICAL", Recording())

    def axis_deg(rgba):  # the mask's principal axis, from +u towards +v, mod 180
        m = cv2.moments((rgba[..., 3] >= 128).astype(np.float32))
        return np.degrees(0.5 * np.arctan2(2 * m["mu11"], m["mu20"] - m["mu02"]))

    dataset = PairDataset(packed["shards"] / "test", S, canonical=True)
    checked = 0
    for index in range(len(dataset)):
        theta = dataset.perturbations(index)[1].theta_deg
        if abs((theta + 90) % 180 - 90) < 20:  # an axis is only defined mod 180: keep turns it can tell apart
            continue
        measured.clear()
        dataset[index]
        stored = decode_view(dataset.view_bytes(int(dataset.pairs["ref"][index])))
        turned_by = (axis_deg(stored) - axis_deg(measured[1]) + 90) % 180 - 90  # counter-clockwise on screen
        assert abs((turned_by - theta + 90) % 180 - 90) < 8.0, (index, theta, turned_by)  # small masks: a few deg
        checked += 1
    assert checked >= 3

