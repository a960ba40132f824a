"""SACPose behaviour: shapes of both presets, gradient flow, ablation switches, weight loading."""

import argparse
import logging
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from sacpose import PRESETS, LossConfig, ModelConfig, SACPose, model_preset, random_rotations
from sacpose.backbone import ViTBackbone
from sacpose.correspondence import positional_encoding
from sacpose.heads import lift_to_query_frame
from sacpose.keypoints import LearnedKeypoints
from sacpose.losses import geometry_loss, points_loss, total_loss
from sacpose.perceptual import VGG19_LAYOUT, _conv_indices
from tests.tiny import TINY_LOSS, TINY_MODEL

# Small enough for fast forward+backward, large enough to hold every module of the paper.
TINY = replace(TINY_MODEL, image_size=64)


def make_batch(B: int, S: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"query": torch.rand(B, 3, S, S, generator=g), "ref": torch.rand(B, 3, S, S, generator=g),
            "query_mask": (torch.rand(B, 1, S, S, generator=g) > 0.5).float(),
            "ref_mask": (torch.rand(B, 1, S, S, generator=g) > 0.5).float(),
            "dR": random_rotations(B, g)}


def params_without_grad(model: torch.nn.Module) -> list[str]:
    return [n for n, p in model.named_parameters()
            if p.requires_grad and (p.grad is None or not torch.any(p.grad != 0))]


def is_rotation(R: torch.Tensor) -> bool:
    eye = torch.eye(3).expand_as(R)
    det = torch.linalg.det(R)
    return torch.allclose(R @ R.mT, eye, atol=1e-4) and torch.allclose(det, torch.ones_like(det), atol=1e-4)


# ----------------------------------------------------------------------------- config

def test_presets_are_data_over_one_builder():
    # the defaults are params.yaml's (tests/test_params.py); a preset changes only what it lists
    assert PRESETS["default"] == {} and model_preset("default", depth=3) == replace(ModelConfig(), depth=3)
    croco = model_preset("croco_vitb")
    assert croco.patch_embed == "linear"  # CroCo checkpoints hold a linear patch projection
    assert (croco.embed_dim, croco.depth, croco.num_heads, croco.image_size, croco.patch_size) == (768, 12, 12, 224, 16)
    assert model_preset("croco_vitb", n_kpt=16).n_kpt == 16
    with pytest.raises(ValueError, match="unknown model preset 'vit_huge'"):
        model_preset("vit_huge")


@pytest.mark.parametrize("kwargs, key", [(dict(image_size=72), "model.image_size"),
                                         (dict(patch_size=12, image_size=96), "model.patch_size"),
                                         (dict(keypoint_heads=3), "model.keypoint_heads")])
def test_config_invariants_name_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        ModelConfig(**kwargs)


# ----------------------------------------------------------------------------- shapes

def check_shapes(out, B, K, S, N, D, P=None, recon=True):
    """K keypoints on N patches; P correspondence points (K, or match_grid^2 cells); recon: L_rec is on."""
    P = P or K
    assert out["mask_logits"].shape == (2 * B, 1, S, S)
    assert out["keypoints"].shape == (2 * B, K, 2)
    assert out["dR"].shape == (D, 3, 3) and is_rotation(out["dR"].detach())
    assert out["points_query"].shape == out["points_ref"].shape == (D, P, 3)
    assert out["confidence"].shape == (D, P)
    assert ((out["keypoints"] >= 0) & (out["keypoints"] <= 1)).all()
    assert ("recon" in out) == recon
    if recon:
        assert out["recon"].shape == (2 * B, 3, S, S)
        assert ((out["recon"] >= 0) & (out["recon"] <= 1)).all()
    if "heatmap" in out:
        assert out["heatmap"].shape == (2 * B, K, N)


def test_forward_shapes_default():
    cfg = ModelConfig()
    model = SACPose(cfg)
    b = make_batch(2, cfg.image_size)
    q, r = model.inputs(b["query"], b["query_mask"]), model.inputs(b["ref"], b["ref_mask"])  # RGB and mask
    K = cfg.num_keypoints
    P = cfg.points_grid ** 2  # the default matches on the stem's finer cells
    check_shapes(model(q, r), 2, K, cfg.image_size, cfg.grid_size ** 2, D=2, P=P, recon=False)
    check_shapes(model(q, r, symmetric=True), 2, K, cfg.image_size, cfg.grid_size ** 2, D=4, P=P, recon=False)
    model.eval()
    R = model.predict_rotation(q, r)
    assert R.shape == (2, 3, 3) and not R.requires_grad and is_rotation(R)


def test_forward_shapes_croco_vitb():
    cfg = model_preset("croco_vitb")
    model = SACPose(cfg, TINY_LOSS).eval()  # ray points: no depth-supervised terms
    b = make_batch(1, 224)
    with torch.no_grad():
        out = model(b["query"], b["ref"])
    check_shapes(out, 1, 48, 224, 196, D=1)
    assert sum(p.numel() for p in model.backbone.parameters()) == 85_646_592  # ViT-B/16 encoder, no pos embed


def test_batch_input_contract_and_symmetric_losses_are_finite():
    model = SACPose(TINY, TINY_LOSS)
    losses = model.compute_losses(make_batch(3, TINY.image_size))
    assert set(losses) == {"loss", "rec", "mask", "rot", "pts", "geo", "match", "rot_error_deg"}
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["loss"].requires_grad and not losses["rot_error_deg"].requires_grad


# ----------------------------------------------------------------------------- gradients

def test_gradients_reach_every_parameter_default():
    torch.manual_seed(0)
    model = SACPose(ModelConfig())
    model.compute_losses(make_batch(2, 64))["loss"].backward()
    assert params_without_grad(model) == []


ABLATIONS = [
    ("keypoints=dense", dict(keypoints="dense"), {}),
    ("keypoints=random", dict(keypoints="random"), {}),
    ("n_kpt=16", dict(n_kpt=16), {}),
    ("self_attention=false", dict(self_attention=False), {}),
    ("cross_attention=false", dict(cross_attention=False), {}),
    ("regression=dense", dict(regression="dense"), {}),
    ("regression=global", dict(regression="global"), {}),
    ("confidence=false", dict(confidence=False), {}),
    ("mask_weight=0", {}, dict(mask_weight=0.0)),
]


@pytest.mark.parametrize("name, model_kw, loss_kw", ABLATIONS, ids=[a[0] for a in ABLATIONS])
def test_ablation_switch_builds_and_trains(name, model_kw, loss_kw):
    torch.manual_seed(0)
    cfg = replace(TINY, **model_kw)
    model = SACPose(cfg, replace(TINY_LOSS, **loss_kw))
    b = make_batch(2, cfg.image_size)
    losses = model.compute_losses(b)
    losses["loss"].backward()
    assert torch.isfinite(losses["loss"])
    assert params_without_grad(model) == []
    model.eval()
    R = model.predict_rotation(b["query"], b["ref"])
    assert R.shape == (2, 3, 3) and is_rotation(R)
    if model_kw.get("regression", "correspondence") != "correspondence":
        assert losses["pts"] == 0
    if model_kw.get("confidence") is False:
        assert torch.equal(model(b["query"], b["ref"])["confidence"], torch.ones(2, cfg.num_keypoints))


def test_test_time_views_are_inverse_and_mirror_consistent():
    """model.test_time_views: "given" is the forward pass's answer; "swap" averages it with the
    reference-as-query answer inverted, so swapping the images inverts the estimate; "mirror_swap"
    adds the mirrored pair, so mirroring the images gives F dR F."""
    torch.manual_seed(0)
    model = SACPose(TINY, TINY_LOSS).eval()
    b = make_batch(3, TINY.image_size, seed=4)
    q, r = b["query"], b["ref"]
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    given = model(q, r, symmetric=False, reconstruct=False)["dR"]
    assert torch.equal(model.estimate(q, r)["dR"], given)
    for views in ("swap", "mirror_swap"):
        model.cfg = replace(TINY, test_time_views=views)
        dR = model.estimate(q, r)["dR"]
        assert is_rotation(dR) and not torch.allclose(dR, given, atol=1e-4)
        assert torch.allclose(model.estimate(r, q)["dR"], dR.mT, atol=1e-5)
        mirrored = model.estimate(q.flip(-1), r.flip(-1))["dR"]
        assert torch.allclose(mirrored, F @ dR @ F, atol=1e-5) == (views == "mirror_swap")
    model.cfg = TINY


def test_random_keypoints_are_fixed_in_eval_and_fresh_in_training():
    model = SACPose(replace(TINY, keypoints="random"), TINY_LOSS)
    b = make_batch(1, TINY.image_size)
    model.eval()
    assert torch.equal(model(b["query"], b["ref"])["keypoints"], model(b["query"], b["ref"])["keypoints"])
    model.train()
    assert not torch.equal(model(b["query"], b["ref"])["keypoints"], model(b["query"], b["ref"])["keypoints"])


# ----------------------------------------------------------------------------- convention

def test_query_points_follow_opencv_axes_and_gt_points_zero_the_loss():
    uv = torch.tensor([[[1.0, 1.0], [0.0, 0.0], [0.5, 0.5]]])  # bottom-right, top-left, centre
    x_q = lift_to_query_frame(uv, torch.full((1, 3), 3.0))
    assert (x_q[0, 0] > 0).all() and (x_q[0, 1, :2] < 0).all() and torch.allclose(x_q[0, 2], torch.tensor([0.0, 0, 1]))
    dR = random_rotations(1, torch.Generator().manual_seed(0))
    x_r = x_q @ dR.mT  # x^R = dR x^Q: query camera -> reference camera
    assert points_loss(x_r, x_q, dR, torch.ones(1, 3), alpha=0.3) < 1e-10
    assert points_loss(x_q @ dR, x_q, dR, torch.ones(1, 3), alpha=0.3) > 1e-3  # transposed dR is wrong


# ----------------------------------------------------------------------------- weight files

def croco_checkpoint(cfg: ModelConfig) -> dict:
    """A fake CroCo pre-training checkpoint: encoder keys of `cfg` plus decoder keys and args."""
    enc = {k: torch.randn_like(v) for k, v in ViTBackbone(cfg).state_dict().items()}
    dec = {"decoder_embed.weight": torch.zeros(8, cfg.embed_dim), "dec_blocks.0.attn.qkv.weight": torch.zeros(24, 8),
           "dec_norm.weight": torch.zeros(8), "mask_token": torch.zeros(1, 1, 8),
           "prediction_head.weight": torch.zeros(768, 8)}
    return {"model": {**enc, **dec}, "args": argparse.Namespace(model="CroCoNet()")}


def test_croco_weights_load(tmp_path):
    ckpt = croco_checkpoint(TINY)
    path = tmp_path / "croco.pth"
    torch.save(ckpt, path)
    model = SACPose(replace(TINY, backbone_weights=str(path)), TINY_LOSS)
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, ckpt["model"][k]), k


def test_croco_weights_wrong_keys_and_shapes_raise(tmp_path):
    ckpt = croco_checkpoint(TINY)
    sd = ckpt["model"]
    del sd["enc_blocks.0.attn.qkv.weight"]
    sd["enc_pos_embed"] = torch.zeros(16, TINY.embed_dim)  # a CroCo v1 (cosine pos embed) key
    path = tmp_path / "bad.pth"
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match=r"(?s)missing keys \(1\): enc_blocks\.0\.attn\.qkv\.weight"
                                         r".*unexpected keys \(1\): enc_pos_embed"):
        SACPose(replace(TINY, backbone_weights=str(path)), TINY_LOSS)
    wide = croco_checkpoint(replace(TINY, embed_dim=64, num_heads=4))
    torch.save(wide, path)
    with pytest.raises(ValueError, match=r"mis-shaped keys \(\d+\): .*"
                                         r"patch_embed\.proj\.weight: file \(64, 3, 16, 16\)"):
        SACPose(replace(TINY, backbone_weights=str(path)), TINY_LOSS)
    with pytest.raises(FileNotFoundError, match="model.backbone_weights"):
        SACPose(replace(TINY, backbone_weights=str(tmp_path / "missing.pth")), TINY_LOSS)


def test_croco_vitb_backbone_has_croco_encoder_names():
    with torch.device("meta"):
        sd = ViTBackbone(model_preset("croco_vitb")).state_dict()
    assert sd["patch_embed.proj.weight"].shape == (768, 3, 16, 16)
    assert sd["enc_blocks.11.attn.qkv.weight"].shape == (2304, 768)
    assert sd["enc_blocks.11.mlp.fc1.weight"].shape == (3072, 768)
    assert set(sd) == {"patch_embed.proj.weight", "patch_embed.proj.bias", "enc_norm.weight", "enc_norm.bias"} | {
        f"enc_blocks.{i}.{n}" for i in range(12) for n in (
            "norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "attn.proj.bias",
            "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias")}


def test_backbone_weights_unset_is_logged(caplog):
    with caplog.at_level(logging.INFO, logger="sacpose"):
        model = SACPose(TINY, TINY_LOSS)
    assert model.perceptual is None
    assert "perceptual loss off: loss.vgg_weights not set" in caplog.text
    assert "backbone randomly initialised" in caplog.text


def test_vgg_perceptual_from_local_file(tmp_path):
    gen = torch.Generator().manual_seed(0)
    state = {}
    for idx, cin, cout in _conv_indices():
        state[f"features.{idx}.weight"] = torch.randn(cout, cin, 3, 3, generator=gen) * (2.0 / (9 * cin)) ** 0.5
        state[f"features.{idx}.bias"] = torch.zeros(cout)
    state["classifier.0.weight"] = torch.zeros(2, 2)  # torchvision extras are ignored
    path = tmp_path / "vgg19.pth"
    torch.save(state, path)
    model = SACPose(TINY, replace(TINY_LOSS, vgg_weights=str(path)))
    assert model.perceptual is not None and not any("perceptual" in k for k in model.state_dict())
    assert len([c for c in VGG19_LAYOUT if c != "M"]) == 16
    b = make_batch(1, TINY.image_size)
    with_vgg = model.compute_losses(b)["rec"]
    model.perceptual = None
    assert with_vgg > model.compute_losses(b)["rec"]  # the perceptual term adds to L_rec
    del state["features.34.weight"]
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"missing keys: \['features\.34\.weight'\]"):
        SACPose(TINY, replace(TINY_LOSS, vgg_weights=str(path)))


# ----------------------------------------------------------------------------- keypoints and surface points

def test_the_mask_steers_learned_keypoint_heatmaps():
    """Cosine similarity cancels the scale F' = F (.) M puts in; the log-mask in the logits does not."""
    torch.manual_seed(0)
    cfg = replace(TINY, keypoints="learned", n_kpt=8)
    extractor = LearnedKeypoints(cfg)
    feats = torch.randn(2, 16, cfg.embed_dim)  # (B, N, C)
    grid_uv = torch.rand(16, 2)
    mask = (torch.rand(2, 16) > 0.5).float()
    heatmap = extractor(feats * mask[..., None], grid_uv, mask).heatmap  # (B, K, N)
    off_mask = (heatmap * (1 - mask[:, None, :])).sum(-1)  # (B, K) mass on zeroed patches
    assert off_mask.max() < 1e-4
    unsteered = extractor(feats * mask[..., None], grid_uv, torch.ones_like(mask)).heatmap
    assert (unsteered * (1 - mask[:, None, :])).sum(-1).mean() > 0.1  # what the mask alone did before


def surface_batch(B: int, S: int, grid: int, seed: int = 0) -> dict[str, torch.Tensor]:
    batch = make_batch(B, S, seed)
    g = torch.Generator().manual_seed(seed + 1)
    for side in ("query", "ref"):
        batch[f"{side}_points"] = torch.rand(B, grid * grid, 3, generator=g) - 0.5
        batch[f"{side}_points_weight"] = (torch.rand(B, grid * grid, generator=g) > 0.3).float()
    return batch


@pytest.mark.parametrize("keypoints", ["dense", "learned"])
def test_match_points_with_geometry_loss_train_every_parameter(keypoints):
    torch.manual_seed(0)
    cfg = replace(TINY, points="match", keypoints=keypoints)
    model = SACPose(cfg, LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0))
    losses = model.compute_losses(surface_batch(2, cfg.image_size, cfg.grid_size))
    losses["loss"].backward()
    assert losses["geo"] > 0 and losses["match"] > 0 and torch.isfinite(losses["loss"])
    assert params_without_grad(model) == []
    model.eval()
    b = make_batch(2, cfg.image_size)
    assert is_rotation(model.predict_rotation(b["query"], b["ref"]))


def test_match_grid_solves_on_the_stem_cells_and_trains_every_parameter():
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=8)  # 4x4 tokens, 8x8 cells
    assert cfg.grid_size == 4 and cfg.points_grid == 8
    model = SACPose(cfg, LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0))
    losses = model.compute_losses(surface_batch(2, cfg.image_size, cfg.points_grid))
    losses["loss"].backward()
    assert losses["geo"] > 0 and losses["match"] > 0 and torch.isfinite(losses["loss"])
    assert params_without_grad(model) == []
    model.eval()
    b = make_batch(2, cfg.image_size)
    out = model(b["query"], b["ref"], reconstruct=False)
    assert out["points_query"].shape == out["points_ref_own"].shape == (2, 64, 3)
    assert out["match_logits"].shape == (2, 64, 64) and is_rotation(out["dR"])


@pytest.mark.parametrize("learned", [False, True])
def test_query_alone_training_scores_only_the_given_direction(learned):
    """loss.both_directions false: the loss is that of the query acting as query alone, so its rotation,
    geometry and match terms are the symmetric forward's first direction, scored alone; every parameter trains."""
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="learned" if learned else "dense",
                  match_grid=0 if learned else 8, fine_depth=0 if learned else 1)  # cells carry grid tokens only
    both = LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0)
    model = SACPose(cfg, replace(both, both_directions=False))
    batch = surface_batch(3, cfg.image_size, cfg.points_grid)
    alone = model.compute_losses(batch)
    alone["loss"].backward()
    assert params_without_grad(model) == []
    model.zero_grad()
    symmetric = SACPose(cfg, both)
    symmetric.load_state_dict(model.state_dict())
    out = symmetric(batch["query"], batch["ref"], symmetric=True)
    first = {k: (v[:3] if k in ("dR", "points_query", "points_ref", "confidence", "match_logits", "match_log_prob")
                 else v) for k, v in out.items()}
    images = torch.cat([batch["query"], batch["ref"]])
    masks = torch.cat([batch["query_mask"], batch["ref_mask"]])
    surface = (torch.cat([batch["query_points"], batch["ref_points"]]),
               torch.cat([batch["query_points_weight"], batch["ref_points_weight"]]))
    expected = total_loss(first, images, masks, torch.cat([batch["dR"], batch["dR"].mT]), both, None, surface)
    for term in ("rot", "pts", "geo", "match", "mask"):
        assert torch.allclose(alone[term], expected[term], atol=1e-5), term
    both_ways = symmetric.compute_losses(batch)
    assert not torch.allclose(both_ways["rot"], alone["rot"])  # the reverse direction counts there


def test_triangulation_changes_only_the_inference_pose():
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=8, triangulate_iters=0,
                  triangulate_train=False)
    plain = SACPose(cfg, LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0))
    tri = SACPose(replace(cfg, triangulate_iters=2, triangulate_prior=0.1), plain.loss_cfg)
    tri.load_state_dict(plain.state_dict())
    b = surface_batch(2, cfg.image_size, cfg.points_grid)
    assert torch.equal(plain.compute_losses(b)["loss"], tri.compute_losses(b)["loss"])  # training solves as before
    plain.eval(), tri.eval()
    with torch.no_grad():
        given, triangulated = plain(b["query"], b["ref"]), tri(b["query"], b["ref"])
    assert torch.equal(given["points_query"], triangulated["points_query"])
    assert is_rotation(triangulated["dR"]) and not torch.allclose(given["dR"], triangulated["dR"], atol=1e-4)


def test_triangulate_train_solves_the_training_pose_as_inference_does():
    """model.triangulate_train: the training forward returns the triangulated dR (the one inference
    returns), so L_rot reaches the monocular depths through the triangulation, with finite gradients."""
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=8, triangulate_iters=2,
                  triangulate_train=False)
    plain = SACPose(cfg, LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0))
    trained = SACPose(replace(cfg, triangulate_train=True), plain.loss_cfg)
    trained.load_state_dict(plain.state_dict())
    b = surface_batch(2, cfg.image_size, cfg.points_grid)
    plain_out, trained_out = plain(b["query"], b["ref"]), trained(b["query"], b["ref"])  # both in training mode
    assert not torch.allclose(plain_out["dR"], trained_out["dR"], atol=1e-4)
    with torch.no_grad():
        inference = trained.eval()(b["query"], b["ref"])["dR"]
    assert torch.allclose(trained_out["dR"], inference, atol=1e-5)
    trained.train()
    loss = trained.compute_losses(b)["loss"]
    loss.backward()
    mono = trained.pose_head.mono.fc1.weight.grad
    assert torch.isfinite(loss) and mono is not None and torch.isfinite(mono).all() and mono.abs().sum() > 0


@pytest.mark.parametrize("cross_rope", [True, False])
def test_cross_rope_off_makes_cross_attention_blind_to_the_other_images_positions(cross_rope):
    """model.cross_rope=False: moving the reference's positions changes nothing a query token gets
    (its own positions still matter, through the self-attention's RoPE)."""
    from sacpose.attention import CrossBlock
    from sacpose.rope import RoPE2D, grid_positions
    torch.manual_seed(0)
    block, rope = CrossBlock(32, 2, cross_rope=cross_rope), RoPE2D(16)
    x, ctx, pos = torch.randn(1, 16, 32), torch.randn(1, 16, 32), grid_positions(4, 4)
    shifted = rope(pos[torch.randperm(16, generator=torch.Generator().manual_seed(1))])  # the same tokens elsewhere
    with torch.no_grad():
        moved = (block(x, ctx, rope(pos), rope(pos)) - block(x, ctx, rope(pos), shifted)).abs().max()
        own = (block(x, ctx, rope(pos), rope(pos)) - block(x, ctx, shifted, rope(pos))).abs().max()
    assert (moved > 1e-4) if cross_rope else (moved < 1e-6)
    assert own > 1e-4


@pytest.mark.parametrize("cell_position", [True, False])
def test_cell_features_carry_their_position_only_with_the_cell_code(cell_position):
    """model.cell_position: with the code, cells of the same stem feature and token context
    differ by where they are; without it they are the same cell to the match."""
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=8, cell_position=cell_position)
    model = SACPose(cfg, LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0))
    stem = torch.randn(1, model.backbone.stem_width(8), 1, 1).expand(1, -1, 8, 8)  # one appearance everywhere
    tokens = torch.randn(1, 1, cfg.embed_dim).expand(1, cfg.grid_size ** 2, -1)  # one context everywhere
    cells = model.fine(model.fine.local(stem), tokens)  # (1, 64, C)
    spread = float((cells - cells.mean(1, keepdim=True)).abs().max())
    assert spread > 1e-2 if cell_position else spread < 1e-5
    losses = model.compute_losses(surface_batch(2, cfg.image_size, cfg.points_grid))
    losses["loss"].backward()
    assert params_without_grad(model) == [] and torch.isfinite(losses["loss"])


@pytest.mark.parametrize("cells,cell_position", [(8, True), (16, True), (8, False)])
def test_cell_mlp_on_tokens_before_upsampling_equals_it_on_the_upsampled_cells(cells, cell_position):
    """FineGrid applies its first layer's token columns on the 4x4 tokens and upsamples after:
    the same cell features as the MLP of [stem, upsampled tokens, position code] per cell."""
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=cells,
                  cell_position=cell_position)
    fine = SACPose(cfg, LossConfig(geometry_weight=1.0)).fine
    stem = torch.randn(3, fine.stem_width, cells, cells)
    tokens = torch.randn(3, cfg.grid_size ** 2, cfg.embed_dim)
    coarse = tokens.transpose(1, 2).reshape(3, cfg.embed_dim, cfg.grid_size, cfg.grid_size)
    up = F.interpolate(coarse, size=cells, mode="bilinear", align_corners=False).flatten(2).transpose(1, 2)
    parts = [stem.flatten(2).transpose(1, 2), up]
    if cell_position:
        parts.append(positional_encoding(2.0 * fine.uv - 1.0, cfg.pe_freqs).expand(3, -1, -1))
    want = fine.norm(fine.mlp(torch.cat(parts, dim=-1)))  # (3, cells^2, C)
    assert torch.allclose(fine(fine.local(stem), tokens), want, atol=1e-5)


def test_fine_blocks_let_a_query_cell_see_the_reference_cells_and_train_every_parameter():
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=8, fine_depth=1)
    model = SACPose(cfg, LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0))
    losses = model.compute_losses(surface_batch(2, cfg.image_size, cfg.points_grid))
    losses["loss"].backward()
    assert params_without_grad(model) == [] and torch.isfinite(losses["loss"])
    with torch.no_grad():  # past the near-zero initial output projections, as after training
        for p in model.fine.blocks.parameters():
            p.normal_(0.0, 0.2)
    query_cells, ref_cells = torch.randn(1, 64, cfg.embed_dim), torch.randn(1, 64, cfg.embed_dim)
    moved = ref_cells.clone()
    moved[0, 5] += torch.randn(cfg.embed_dim)  # one reference cell changes: every query cell's refined feature changes
    before, after = model.fine.refine(query_cells, ref_cells), model.fine.refine(query_cells, moved)
    assert before.shape == (1, 64, cfg.embed_dim) and ((before - after).abs().sum(-1) > 1e-6).all()


def test_dual_softmax_matching_trains_every_parameter_and_prefers_mutual_matches():
    torch.manual_seed(0)
    cfg = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=8)
    model = SACPose(cfg, LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0))
    losses = model.compute_losses(surface_batch(2, cfg.image_size, cfg.points_grid))
    losses["loss"].backward()
    assert losses["match"] > 0 and torch.isfinite(losses["loss"]) and params_without_grad(model) == []
    model.eval()
    b = make_batch(2, cfg.image_size)
    out = model(b["query"], b["ref"], reconstruct=False)
    log_prob = out["match_log_prob"]  # (B, M, N): row softmax times column softmax
    expected = torch.log_softmax(out["match_logits"], -1) + torch.log_softmax(out["match_logits"], -2)
    assert torch.allclose(log_prob, expected, atol=1e-5) and is_rotation(out["dR"])
    # two query cells that both point at reference cell 0: the column softmax splits its mass
    logits = torch.full((1, 2, 2), -5.0)
    logits[0, :, 0] = 5.0
    dual = (torch.log_softmax(logits, -1) + torch.log_softmax(logits, -2)).exp()
    assert torch.allclose(dual[0, :, 0], torch.tensor([0.5, 0.5]), atol=1e-3)


@pytest.mark.parametrize("kwargs, message", [(dict(match_grid=6), "stem stage"), (dict(match_grid=8, points="ray"), "points=match"),
                                             (dict(match_grid=8, patch_embed="linear"), "patch_embed=conv")])
def test_match_grid_must_be_a_stem_stage_of_the_matching_head(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ModelConfig(**kwargs)


def test_geometry_loss_is_zero_at_the_rendered_points_and_ignores_the_background():
    dR = random_rotations(2, torch.Generator().manual_seed(0))  # (D, 3, 3)
    target = torch.randn(2, 5, 3)
    weight = torch.tensor([[1.0, 1, 1, 0, 0], [1, 1, 0, 0, 1]])
    x_r = target @ dR.mT
    assert geometry_loss(target, x_r, target, weight, dR) < 1e-10
    noisy = target.clone()
    noisy[weight == 0] += 5.0  # background keypoints may be anywhere
    assert geometry_loss(noisy, noisy @ dR.mT, target, weight, dR) < 1e-10
    assert geometry_loss(target, target @ dR, target, weight, dR) > 1e-2  # transposed dR is wrong


def test_geometry_loss_needs_match_points():
    with pytest.raises(ValueError, match="geometry_weight"):
        SACPose(replace(TINY, points="ray"), LossConfig(geometry_weight=1.0))


def test_match_targets_find_the_reference_keypoint_that_sees_the_point():
    from sacpose.losses import match_targets
    g = torch.Generator().manual_seed(0)
    dR = random_rotations(1, g)
    ref = torch.rand(1, 6, 3, generator=g) - 0.5  # reference keypoints' surface points (ref axes)
    order = torch.tensor([[4, 0, 5, 2, 1, 3]])
    query = ref[:, order[0]] @ dR  # the same points in query axes, shuffled: x^Q = dR^T x^R
    query[0, 5] += 3.0  # one point nobody sees
    w = torch.ones(1, 6)
    targets = match_targets(query, w, ref, w, dR, radius=0.05)
    assert targets[0, :5].tolist() == order[0, :5].tolist() and targets[0, 5] == -1
    w_ref = w.clone()
    w_ref[0, 4] = 0  # a background reference keypoint is never a match
    assert match_targets(query, w, ref, w_ref, dR, radius=0.05)[0, 0] == -1


@pytest.mark.parametrize("cross_attention", [True, False])
def test_cross_attention_off_leaves_every_correspondence_block_blind_to_the_other_image(cross_attention):
    """model.cross_attention=False (the paper's 'w/o Cross'): in every block of the correspondence
    module and of the fine blocks that took over its cross-image work, an image's output is a
    function of its own input alone, so a different reference changes nothing on the query side."""
    from sacpose.attention import CrossBlock
    torch.manual_seed(0)
    model = SACPose(replace(ModelConfig(), cross_attention=cross_attention)).eval()
    blocks = [m for part in (model.correspondence, model.fine) for m in part.modules() if isinstance(m, CrossBlock)]
    assert len(blocks) == ModelConfig().correspondence_depth + ModelConfig().fine_depth
    calls = []
    hooks = [b.register_forward_hook(lambda m, args, out: calls.append((args[0], out))) for b in blocks]
    b1, b2 = make_batch(2, 64, seed=1), make_batch(2, 64, seed=2)
    query, ref1, ref2 = (model.inputs(b[f"{side}"], b[f"{side}_mask"]) for b, side in ((b1, "query"), (b1, "ref"), (b2, "ref")))
    with torch.no_grad():
        model(query, ref1, symmetric=False, reconstruct=False)
        first, calls[:] = list(calls), []
        model(query, ref2, symmetric=False, reconstruct=False)
    for h in hooks:
        h.remove()
    compared = 0
    for (x1, out1), (x2, out2) in zip(first, calls, strict=True):
        same_input = (x1 - x2).flatten(1).abs().amax(1) < 1e-7  # rows (images) whose input did not change
        if same_input.any():
            compared += 1
            changed = float((out1 - out2)[same_input].abs().max())
            assert changed < 1e-6 if not cross_attention else changed > 1e-4
    # off: every block saw the same query input twice; on: the first one's output already differs
    assert compared == len(blocks) if not cross_attention else compared >= 1


@pytest.mark.parametrize("self_attention", [True, False])
def test_self_attention_off_leaves_each_cell_blind_to_the_others_of_its_image(self_attention):
    """model.self_attention=False (the paper's 'w/o Self'): in every correspondence and fine block of
    the model, changing one query token's input changes no other token's output."""
    from sacpose.attention import CrossBlock
    torch.manual_seed(0)
    model = SACPose(replace(ModelConfig(), self_attention=self_attention)).eval()
    blocks = [m for part in (model.correspondence, model.fine) for m in part.modules() if isinstance(m, CrossBlock)]
    assert len(blocks) == ModelConfig().correspondence_depth + ModelConfig().fine_depth
    for block in blocks:
        for weight in block.parameters():  # trained-like weights: some projections start at zero
            weight.data.normal_(0.0, 0.2)
        x, ctx = torch.randn(1, 16, ModelConfig().embed_dim), torch.randn(1, 16, ModelConfig().embed_dim)
        moved = x.clone()
        moved[0, 0] += torch.randn(ModelConfig().embed_dim)  # (a constant would vanish in the layer norm)
        with torch.no_grad():
            others = (block(x, ctx) - block(moved, ctx))[0, 1:].abs().max()
        assert (others < 1e-6) if not self_attention else (others > 1e-4)


@pytest.mark.parametrize("patch_embed", ["linear", "conv"])
def test_mask_input_reads_the_mask_and_nothing_outside_it(patch_embed):
    """model.mask_input: the network reads RGB times the mask and the mask as a fourth channel, so what lies
    outside the mask (a pasted background) changes no answer, while the mask itself does; without it the
    same background change moves the answer. Training reaches the mask channel's weights."""
    torch.manual_seed(0)
    cfg = replace(TINY, mask_input=True, patch_embed=patch_embed)
    model = SACPose(cfg, TINY_LOSS).eval()
    b = make_batch(2, cfg.image_size, seed=5)
    q_mask, r_mask = b["query_mask"], b["ref_mask"]
    background = torch.rand(b["query"].shape, generator=torch.Generator().manual_seed(9))
    pasted = b["query"] * q_mask + background * (1 - q_mask)  # the same object, another background
    given, other = model.inputs(b["query"], q_mask), model.inputs(pasted, q_mask)
    assert given.shape == (2, 4, cfg.image_size, cfg.image_size) and torch.equal(given, other)
    ref = model.inputs(b["ref"], r_mask)
    dR = model.estimate(given, ref)["dR"]
    assert is_rotation(dR) and torch.equal(model.estimate(other, ref)["dR"], dR)
    grown = torch.maximum(q_mask, torch.roll(q_mask, 3, dims=-1))  # another outline over the same pixels
    assert not torch.allclose(model.estimate(model.inputs(b["query"], grown), ref)["dR"], dR, atol=1e-4)
    rgb = SACPose(replace(cfg, mask_input=False), TINY_LOSS).eval()
    assert rgb.inputs(b["query"], q_mask).shape[1] == 3
    assert not torch.allclose(rgb.estimate(pasted, b["ref"])["dR"], rgb.estimate(b["query"], b["ref"])["dR"], atol=1e-4)
    model.train()
    model.compute_losses(b)["loss"].backward()
    first = model.backbone.patch_embed.proj if patch_embed == "linear" else model.backbone.patch_embed.stem[0]
    assert first.weight.shape[1] == 4 and torch.any(first.weight.grad[:, 3] != 0)
    with pytest.raises(ValueError, match=r"backbone expects \(B, 4"):
        model(b["query"], b["ref"])  # RGB alone: the caller forgot model.inputs


def test_mask_input_refuses_rgb_backbone_weights():
    with pytest.raises(ValueError, match="model.mask_input"):
        ModelConfig(mask_input=True, patch_embed="linear", backbone_weights="croco.pth")
