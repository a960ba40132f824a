"""Fine-tuning on LINEMOD's training objects: continues from a model file on the fixture's photos,
and refuses objects the linemod section scores."""
from __future__ import annotations

import pytest
import torch

from pipeline.formats.real_export import export_bop
from pipeline.config import to_mapping
from pipeline.stages.finetune import finetune
from pipeline.params import parse_params
from pipeline.formats.real_views import RealDataError
from pipeline.evaluation.real import real_sections
from sacpose.checkpoint import load_model, save_model
from sacpose.model import SACPose
from sacpose.training import weights_digest
from tests.real_fixtures import rendered  # noqa: F401 - a fixture
from tests.test_real_eval import TINY
from tests.tiny import TINY_LOSS


@pytest.fixture(scope="module")
def setup(rendered, tmp_path_factory):
    base = tmp_path_factory.mktemp("finetune")
    export_bop(rendered["views"], base / "lm")
    torch.manual_seed(0)
    save_model(base / "init.pt", SACPose(TINY, TINY_LOSS), {"model": to_mapping(TINY), "loss": to_mapping(TINY_LOSS)})
    params = parse_params({"train": {"epochs": 1, "batch_size": 4, "device": "cpu", "warmup_steps": 1},
                           "evaluate": {"linemod": {"root": str(base / "lm"), "objects": ["3"], "pairs_per_object": 4}}})
    return base, params


def test_finetuning_continues_from_the_model_and_is_scored_beside_it(setup):
    base, params = setup
    out = finetune(params, str(base / "lm"), ("1", "2"), base / "init.pt", base / "sacpose_lm.pt")
    tuned, meta = load_model(out)
    init, _ = load_model(base / "init.pt")
    assert meta["finetuned_from"] == str(base / "init.pt") and meta["finetune"]["objects"] == ["1", "2"]
    assert meta["finetune"]["pairs"] == sum(min(4, n) for n in _candidates(params, base))
    assert tuned.cfg == init.cfg and weights_digest(tuned) != weights_digest(init)
    sections = real_sections({"sacpose": init, "sacpose_lm": tuned}, params, torch.device("cpu"))
    section = sections["linemod"][0]
    assert list(section["sacpose_lm"]["per_object"]) == ["obj_000003"]  # scored only on the held-out object
    assert section["sacpose_lm"]["mae_deg"] != section["sacpose"]["mae_deg"]


def _candidates(params, base):
    """Ordered pairs of each training object's views under the 90 deg limit (in-plane zeroed)."""
    import numpy as np
    from pipeline.formats.bop import read_bop
    from pipeline.evaluation.real import pair_angles_deg, zero_inplane
    counts = []
    for obj_id in (1, 2):
        R = np.stack([i.R for i in read_bop(base / "lm", "test", [obj_id]).instances])
        angles = pair_angles_deg(zero_inplane(R))
        counts.append(int((angles[~np.eye(len(R), dtype=bool)] < params.evaluate.linemod.max_pair_angle_deg).sum()))
    return counts


def test_tuning_on_a_held_out_object_is_refused(setup):
    base, params = setup
    with pytest.raises(RealDataError, match=r"objects \[3\] are also evaluate.linemod.objects"):
        finetune(params, str(base / "lm"), ("2", "3"), base / "init.pt", base / "bad.pt")
    assert not (base / "bad.pt").exists()


def test_finetuning_fits_the_pairs_it_tunes_on(setup):
    """Not just different weights: scored on the very pairs it was tuned on (the same seeded draw),
    the tuned model errs far less than the model it started from."""
    base, _ = setup
    linemod = {"root": str(base / "lm"), "objects": ["1", "2"], "pairs_per_object": 4}
    # 80 epochs at 1e-3 end at 20 to 25 deg on one or two threads; 40 at 3e-3 ended anywhere from 45 to 79
    params = parse_params({"train": {"epochs": 80, "batch_size": 4, "device": "cpu", "warmup_steps": 1, "lr": 1e-3,
                                     "augment_inplane_p": 0.0, "augment_background_p": 0.0,
                                     "augment_residual_turn_p": 0.0},
                           "evaluate": {"linemod": {**linemod, "objects": ["3"]}}})
    out = finetune(params, str(base / "lm"), ("1", "2"), base / "init.pt", base / "fitted.pt")
    scoring = parse_params({"evaluate": {"linemod": linemod}})
    section = real_sections({"init": load_model(base / "init.pt")[0], "tuned": load_model(out)[0]}, scoring,
                            torch.device("cpu"))["linemod"][0]
    before, after = section["init"]["mae_deg"], section["tuned"]["mae_deg"]
    assert after < 0.5 * before, (before, after)
