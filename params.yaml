# Every setting and seed of the pipeline, one section per stage.
# Loaded and validated by pipeline/params.py; an unknown key or a bad value is an error.
# Each stage declares in dvc.yaml the keys it reads, so a change reruns only what it affects.

meshes:  # mesh set to index: "procedural" (embedded), a folder ROOT/<category>/<object>, or a CSV manifest
  source: procedural
  seed: 0
  objects_per_category: 60  # 20 before: a model that fits its training pairs now generalises better from more objects (docs/probes.md)
  assemblies: 3000  # random part assemblies (category "assembly"): with split.train_objects_per_category 1 nearly all of the training set; 3000 against 1500 0.4 to 1.2 deg better on unseen categories and 1.0 to 1.1 on the seen categories' validation objects over a whole run, two seeds (docs/probes.md)
  assembly_mirror_p: 0.0  # share of the assemblies made mirror-symmetric (reflected in a plane through them)
  assembly_lathe_p: 0.0  # chance that an assembly part is a random surface of revolution; both 0: the assemblies as before
  shape_families:  # object-like training families (train only, like the assemblies): objects of each
    blob: 0  # deformed spheres: stones, fruit, gourds
    vessel: 0  # surfaces of revolution with handles, spouts, lids: bottles, vases, jugs
    solid: 0  # superquadrics: rounded boxes, cushions, capsules
  appearance:  # weights of the procedural objects' appearance modes, one drawn per object
    parts: 1.0  # each part its own palette colour, with two gradients and stripes
    single: 0.0  # one palette colour for the object, gradients and stripes kept
    plain: 0.0  # one flat material colour (white, grey, black, wood, metal, plastic)
    two_tone: 0.0  # a body material and an accent material on other parts
    textured: 0.0  # a material under smooth noise, a printed band half the time
  appearance_categories: []  # categories that draw from appearance (the rest keep parts); [] = all
  categories: []
  max_file_mb: 256.0
  max_faces: 2000000
  workers: 0  # processes building the procedural set; 0 = one per core (the same files for any number)
  lvis_annotations: null  # Objaverse-LVIS category -> uids JSON; set: source is a Zero123 views_release root (README)

render:
  backend: pyrender  # pyrender | blender | views_release (import Zero123 renders listed by the mesh index)
  image_size: 128  # square image side, px; 128 renders the split 2.5x faster than 256 (120 against 298 s) for the 64 px model input, and packs in half the time (docs/probes.md, seventeenth stop)
  views_per_object: 12
  radius_range: [1.5, 2.2]
  hfov_deg: 49.1
  elevation_range_deg: null
  roll_range_deg: null
  light_intensity_range: [2.0, 4.0]
  light_elevation_range_deg: [10.0, 90.0]
  ambient_range: [0.3, 0.6]
  fill_lights: 0  # up to this many dimmer directional fill lights per object (0 to N drawn)
  gloss_p: 0.0  # share of objects rendered glossy (half of them metallic); pyrender only
  antialias: false  # pyrender 4x MSAA / Workbench 8 samples; off is ~2.5x faster on CPU GL and RGB edges match the mask
  save_depth: true  # store 16-bit depth PNGs (millimetres); pack carries them to the surface-point targets of L_geo
  workers: 0  # render processes; 0 = cores
  executor: pool  # pool: processes on this machine; ray: one Ray task per object (README: Rendering on a Ray cluster)
  ray_address: null  # ray: null starts a local Ray; auto or HOST:PORT joins a cluster
  ray_cpus_per_task: 1.0  # Ray CPUs per object task
  ray_gpus_per_task: 0.0  # Ray GPUs per object task (Cycles on GPUs)
  ray_max_retries: 3  # retries of a task whose worker died
  seed: 0
  max_faces: 1000000  # objects above are rejected
  png_compression: 1  # cv2 PNG level
  blender:
    engine: workbench
    samples: 16  # Cycles samples per pixel
    denoise: false  # Cycles OpenImageDenoise
    max_bounces: 4  # Cycles light bounces
    threads: 0
    device: auto  # Cycles: auto (a GPU Blender sees, else CPU), cpu, cuda, optix, hip

split:
  seed: 0
  test_categories: []
  test_category_count: 3
  train_only_categories: [assembly, blob, vessel, solid]  # never unseen: the extra procedural families are training diversity, not categories
  val_fraction: 0.1
  train_objects_per_category: 1  # training objects kept per seen category (after val; assemblies are not capped); 0 = all (set it for a mesh set of your own). One: the assemblies carry the training; 1.0 to 1.8 deg better on unseen categories over a whole run than 18 (docs/probes.md)

pack:
  seed: 0
  max_pair_angle_deg: 90.0
  min_mask_px: 25
  train_pairs_per_object: 12  # 2709 training objects x 12 = 2032 steps an epoch, 6096 in 3 epochs: the 30-minute budget of make repro on 2 cores with model.triangulate_train (13 pairs without it: 29 min 15 s in the seventeenth stop; 24 pairs instead of 12 were level: docs/probes.md)
  eval_pairs_per_object: 12
  shard_mb: 64.0
  image_codec: lz4  # view crops: lz4 (raw RGBA in an LZ4 frame; decodes 9x faster than PNG, 1.6x its size) | png
  background_dir: null

model:
  image_size: 64  # square input size in pixels (multiple of patch_size)
  patch_size: 16  # ViT patch size (power of two: the decoder upsamples by it)
  canonical_inplane: true  # turn each input so its intensity centroid is below its mask centroid (ORB's orientation); folded into dR
  patch_embed: conv  # stride-2 conv stem (trains from scratch far better) | linear (ViT, CroCo weights)
  embed_dim: 128  # token width C, shared by all modules
  depth: 2  # backbone transformer blocks
  num_heads: 4  # backbone attention heads
  mlp_ratio: 4.0  # hidden width of every MLP / embed_dim
  rope_base: 100.0  # RoPE frequency base (CroCo v2 uses RoPE100)
  backbone_weights: null  # local CroCo checkpoint for the backbone; None = random init
  interaction_depth: 0  # feature interaction blocks L; 0 with fine_depth 2 (against 1 and 1): 3.5 deg better on validation and 4.2 on unseen categories over a whole run, for about 1.2x a step (docs/probes.md, fourteenth stop)
  interaction_heads: 4  # feature interaction attention heads
  keypoints: dense  # every patch (ablation "dense"; at a 4x4 grid 48 learned queries oversample 16 patches at 2.3x the cost) | learned (paper) | random
  n_kpt: 48  # number of keypoints N_kpt (ignored for keypoints=dense)
  keypoint_depth: 4  # keypoint blocks (cross-attn to patches, self-attn, FFN)
  keypoint_heads: 4  # keypoint attention heads
  keypoint_tau: 0.1  # temperature of the cosine-similarity heatmap softmax
  splat_sigma: 0.15  # Gaussian splat sigma in [0, 1] image units
  decoder_dim: 64  # channels of the first upsampling stage (halved per stage, min 16)
  correspondence_depth: 1  # correspondence blocks on the 4x4 tokens (RoPE self-attn, RoPE cross-attn, MLP); the cross-image blocks now run on the 8x8 cells (fine_depth)
  correspondence_heads: 4  # correspondence attention heads
  self_attention: true  # self-attention among query keypoints (ablation 'w/o Self')
  cross_attention: true  # cross-attention to reference keypoints (ablation 'w/o Cross')
  regression: correspondence  # 3D correspondences + wSVD (paper) | mean of per-keypoint 6D rotations | 6D from pooled feature
  confidence: true  # predict per-keypoint confidence c (False: c = 1, ablation)
  svd_gradient_floor: 0.05  # floor of the singular-value sums in the wSVD gradient (1e-6: none to speak of)
  svd_centre: true  # wSVD about the weighted centroids of the two point sets (a translation allowed), not the origin: a centre misjudged by one image's monocular points does not bias dR (docs/probes.md)
  points: match  # ray = normalise([x, y, pseudo-depth]) (paper) | object = object-centred points in camera axes, supervised by depth | match = x^R a soft match among the reference's own points
  match_grid: 8  # cells per side of the correspondence grid on the conv stem's 8x8 map (64 matches, not 16 tokens); 0 = the token grid
  fine_depth: 2  # blocks of self-attention among the query cells and cross-attention to the reference cells before matching (match_grid > 0): LoFTR's fine level; all the cross-image work but one token block is here
  refine_grid: 0  # > 0 (16, twice match_grid): each query sub-cell of the stem's 16x16 map matched again within a window around its 8x8 cell's best match, and dR solved on the sub-cells (LoFTR's fine level at 256 x W^2 logits, not a dense 256 x 256); 0 = off (sacpose/refine.py)
  refine_dim: 64  # feature width of the sub-cells (model.refine_grid)
  refine_window: 4  # reference sub-cells per side of each window: the best cell's 2 x 2 and a ring of one (model.refine_grid)
  cross_rope: true  # RoPE on both sides of every cross-attention between the two images; false: they attend without positions (no prior on where a match lies)
  cell_position: true  # a sinusoidal code of each cell's (u, v) in its feature; false: the cells match by appearance and context alone (the lift keeps its own code)
  match_tau: 0.05  # temperature of the cosine match logits (points=match)
  matcher: dual_softmax  # points=match: softmax (row softmax, confidence MLP) | dual_softmax (row x column softmax, LoFTR; confidence MLP) | sinkhorn (dustbin optimal transport, confidence = mass off the dustbin)
  sinkhorn_iters: 10  # Sinkhorn iterations (matcher=sinkhorn)
  match_context: false  # points=match: match against the reference cells refined with the query as their reference (both sides see the other)
  keypoint_encoder: true  # add an MLP embedding of keypoint (u, v) to its feature before correspondence (SuperGlue)
  pe_freqs: 6  # sinusoidal frequencies of PE(x^Q) fed to the reference-point MLP
  test_time_views: mirror_swap  # inference: given | swap (also the reference as query, inverted) | mirror_swap (and both mirrored, unmirrored): the chordal mean of the answers; 1.1 deg better on unseen categories than given (docs/probes.md)
  triangulate_iters: 2  # inference (points=match): rounds of re-estimating both sides' depths (z) from dR by two-view triangulation, then dR again; 0 = the wSVD alone. 2: 1.2 deg better on validation on the same trained model (docs/probes.md)
  triangulate_prior: 0.1  # weight of the monocular depths against the triangulation
  triangulate_train: true  # training too: L_rot on the triangulated dR (the solver inference uses); at equal steps test Acc@15 +1.9 points, 1.03x a step (docs/probes.md, seventeenth stop)

loss:
  pts_weight: 1.0  # weight of L_pts (3D keypoint loss)
  rec_weight: 0.0  # weight of L_rec (reconstruction, per image); 0 skips the decoder (28 % of a CPU step, level accuracy: docs/probes.md)
  rot_weight: 2.0  # weight of L_rot (L1 on 6D)
  mask_weight: 10.0  # weight of L_mask (BCE); 0 = ablation without mask loss
  alpha: 0.3  # confidence regulariser alpha in c e - alpha log c
  rec_pixel_weight: 5.0  # lambda_1: masked pixel MSE inside L_rec
  rec_perceptual_weight: 1.0  # lambda_2: VGG19 perceptual term inside L_rec
  vgg_weights: null  # local VGG19 state dict (torchvision key names); None = no perceptual term
  geometry_weight: 10.0  # L_geo: x^Q, x^R against the rendered surface points (needs model.points=object|match and render.save_depth); 0 = off
  match_weight: 10.0  # L_match (x2 the previous 5: matching is what limits the model, docs/probes.md): cross-entropy of the match logits against the rendered correspondences (points=match)
  match_radius: 0.15  # world units within which a moved query surface point matches a reference keypoint
  match_sigma: 0.0  # > 0: L_match targets a Gaussian of this sigma (world units) over the reference keypoints near the true point, not the nearest alone
  matchability_weight: 0.0  # points=match: > 0 trains the confidence by BCE towards the probability of the true match (0 where none is) instead of alpha log c
  both_directions: true  # training: each image of a pair acts as query, the loss over both directions; false: the query alone (about 0.7x a step)

train:
  seed: 0
  epochs: 3  # 6096 steps of 16 pairs (the 32508 pairs of an epoch are distinct); steps are what the model is short of (4572 steps: 3.2 deg and 2.4 points of Acc@15 behind, docs/probes.md, seventeenth stop); make repro takes about 29 min on a 2-core machine (README, "Time")
  batch_size: 16  # pairs per step per process
  optimizer: adamw
  lr: 0.001  # 3.2 deg better than 3e-4 on unseen categories at 3000 steps; 2e-3 is worse (docs/probes.md)
  weight_decay: 0.05
  schedule: cosine
  warmup_steps: 100
  step_epochs: 200
  step_gamma: 0.1
  grad_clip: 1.0  # max gradient norm; 0 = off
  workers: 0  # DataLoader workers; on 2 CPU cores the model, not decoding, is the cost
  augment_inplane_p: 0.5  # per image: in-plane turn U[-180, 180], folded into dR (with model.canonical_inplane the canonical turn, measured on the turned image, undoes it up to resampling)
  augment_background_p: 0.5  # per image: random background behind the mask
  augment_residual_turn_p: 0.3  # per pair: the query turned again after its canonical turn, U[-deg, deg], so the in-plane residuals the shading leaves are learned (with dual_softmax 2.5 deg better on unseen categories: docs/probes.md)
  augment_residual_turn_deg: 180.0
  augment_colour_p: 0.0  # per image: the object's RGB times brightness x per-channel gains U[1 - s, 1 + s], before the canonical turn is measured
  augment_colour_strength: 0.3
  augment_mirror_p: 0.0  # per pair: both images mirrored left-right, dR -> F dR F with F = diag(-1, 1, 1): a mirrored object
  ema_decay: 0.0  # > 0: an exponential moving average of the weights is scored each epoch and saved as the model
  device: auto
  amp: false  # bfloat16 autocast on CUDA
  compile: auto  # torch.compile the training step (inductor): auto = runs of 10000 steps or more (2 CPU cores: a step 0.83x, but a cold compile of about 3 min that the default 6096 steps do not pay back) | always | never
  deterministic: true  # deterministic torch algorithms
  log_every_steps: 10
  max_steps: 0  # stop after this many steps; 0 = all epochs
  val_pairs_per_epoch: 1024  # validation pairs (evenly spaced) behind the per-epoch curve; 0 = all (20 s an epoch for the 4248 on 2 cores); evaluate scores all

evaluate:
  seed: 0  # RANSAC seed of the SIFT baseline
  thresholds_deg: [15.0, 30.0]
  angle_bin_deg: 15.0
  baselines: [identity, canonical, sift]  # canonical: identity between the canonically turned images
  val_baselines: [identity, canonical]  # the validation pairs' baselines: SIFT there was 68 of evaluate's 155 s (the test's SIFT row stays)
  workers: 0  # processes of the SIFT baseline (the same answers for any number); 0 = one per core
  compare_models: []  # further model files (e.g. a `global` ablation) scored on the same pairs
  linemod:  # LINEMOD in BOP format (README: Real images); off while root is null
    root: null  # the BOP dataset folder, e.g. /data/bop/lm
    split: test
    objects: [cat, benchvise, cam, driller, duck]  # the paper's five unseen objects; names or BOP ids as text
    pairs_per_object: 1000
    max_pair_angle_deg: 90.0  # after zeroing each camera's in-plane (first ZXZ Euler) angle
    seed: 0
    background: keep  # keep: the photo around the object | black: zero outside the mask
  co3d:  # CO3D v2 (README: Real images); off while root is null
    root: null  # the folder holding <category>/frame_annotations.jgz
    categories: [ball, book, couch, frisbee, hotdog, kite, remote, sandwich, skateboard, suitcase]  # RelPose++'s unseen 10
    pairs_per_sequence: 10
    sequences_per_category: 0  # 0 = every sequence
    seed: 0
    background: keep
  mesh_sets:  # extra mesh sets scored without retraining (stage eval_sets), each a section of metrics/eval.json
    - name: dev_pybullet  # the development set: pybullet 3.2.7's bundled meshes (rocks, duck, bunny, lego, trays)
      source: pybullet_data
    - name: test_plain  # the unseen test objects again, one flat colour each (split.seed 0 draws these categories)
      source: procedural
      categories: [lamp, mug, teapot]
      objects_per_category: 60
      seed: 0
      appearance: {parts: 0.0, plain: 1.0}

gate:  # regression gate of scheduled retraining: python -m pipeline.stages.gate
  baseline: reference/baseline_eval.json  # committed reference metrics
  split: test
  method: sacpose
  max_mae_increase_deg: 3.0
  max_acc30_drop: 0.05
