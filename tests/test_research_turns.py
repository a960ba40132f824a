"""research turns: the canonical baseline under turn estimators, and its world-up oracle's meaning."""
import json

import numpy as np

from pipeline.pairs.loader import PairDataset
from research.turn_screen import canonical_errors, main, turn_pointing_down, world_up_turn
from sacpose.preprocess import canonical_turn_deg
from tests.synthetic_views import build_packed


def test_turn_pointing_down_is_the_gradient_turns_convention():
    # an object brighter towards +u: its shading gradient points right, so both turn it by +90 deg
    v, u = np.mgrid[0:48, 0:48]
    rgba = np.zeros((48, 48, 4), np.uint8)
    inside = (u - 24) ** 2 + (v - 24) ** 2 < 20 ** 2
    rgba[..., :3] = (40 + 4 * u)[..., None].astype(np.uint8)
    rgba[..., 3] = np.where(inside, 255, 0)
    assert abs(turn_pointing_down(np.array([1.0, 0.0])) - canonical_turn_deg(rgba)) < 1.0
    assert abs(turn_pointing_down(np.array([0.0, 1.0]))) < 1e-9


def test_the_world_up_oracle_undoes_the_pairs_perturbations_exactly(tmp_path, capsys):
    paths = build_packed(tmp_path)
    split = paths["shards"] / "test"
    chosen, errors = canonical_errors(split, {"world_up": world_up_turn}, pairs=40)
    dataset = PairDataset(split, 64, augment=False, verify=False)
    # the synthetic cameras look at the object with world +z up (no roll), so turning world up straight down
    # in both views leaves the pair's rotation as drawn, before its in-plane perturbations
    thetas = dataset.pairs["ref_theta_deg"][chosen]
    assert np.abs(thetas).max() > 30.0  # the stored perturbations are real turns
    away_from_poles = np.array([max(abs(dataset.view_R[int(dataset.pairs[s][i])][2, 2]) for s in ("query", "ref")) < 0.95
                                for i in chosen])
    assert away_from_poles.sum() >= 10
    np.testing.assert_allclose(errors["world_up"][away_from_poles], dataset.pairs["angle_deg"][chosen][away_from_poles],
                               atol=1e-3)

    out = tmp_path / "turns.json"
    assert main([str(split), "--pairs", "40", "--json", str(out)]) == 0
    result = json.loads(out.read_text())[str(split)]
    assert result["pairs"] == len(chosen) and set(result) == {"pairs", "gradient", "world_up"}
    assert result["world_up"]["share_over_120"] == 0.0
    assert main([str(tmp_path)]) == 2 and "not a packed split" in capsys.readouterr().err
