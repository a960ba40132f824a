# Every setting and seed of the pipeline, one section per stage.
# Loaded and validated by pipeline/params.py; an unknown key or a bad value is an error.
# Each stage declares in dvc.yaml the keys it reads, so a change reruns only what it affects.

meshes:  # mesh set to index: "procedural" (embedded), a folder ROOT/<category>/<object>, or a CSV manifest
  source: procedural
  seed: 0  # seed of the procedural shapes
  objects_per_category: 60  # procedural objects built per category (seen and unseen categories alike)
  assemblies: 2200  # random part assemblies (category "assembly", train only) added to the procedural set
  assembly_mirror_p: 0.0  # share of the assemblies made mirror-symmetric (reflected in a plane through them)
  assembly_lathe_p: 0.0  # chance that an assembly part is a random surface of revolution
  shape_families:  # object-like training families (train only, like the assemblies): objects of each
    blob: 300  # deformed spheres: stones, fruit, gourds
    vessel: 300  # surfaces of revolution with handles, spouts, lids: bottles, vases, jugs
    solid: 200  # superquadrics: rounded boxes, cushions, capsules
  appearance:  # weights of the procedural objects' appearance modes, one drawn per object
    parts: 0.5  # each part its own palette colour, with two gradients and stripes
    single: 0.1  # one palette colour for the object, gradients and stripes kept
    plain: 0.2  # one flat material colour (white, grey, black, wood, metal, plastic)
    two_tone: 0.1  # a body material and an accent material on other parts
    textured: 0.1  # a material under smooth noise, a printed band half the time
  appearance_categories: [assembly, blob, vessel, solid]  # categories drawing from appearance (others: parts); [] = all
  categories: []  # procedural categories to build (LVIS categories with lvis_annotations); [] = all
  max_file_mb: 256.0  # mesh files above this size (MB) are rejected unread
  max_faces: 2000000  # meshes with more faces are rejected
  workers: 0  # processes building the procedural set; 0 = one per core (the same files for any number)
  lvis_annotations: null  # Objaverse-LVIS category -> uids JSON; set: source is a Zero123 views_release root (README)

render:
  backend: pyrender  # pyrender | blender | views_release (import Zero123 renders listed by the mesh index)
  image_size: 128  # square image side, px
  views_per_object: 12  # views rendered per object
  radius_range: [1.5, 2.2]  # camera distance from the object's centre, world units (object's longest side = 1)
  hfov_deg: 49.1  # horizontal field of view, deg
  elevation_range_deg: null  # camera elevation above the world xy plane, deg; null = the whole sphere
  roll_range_deg: null  # in-plane camera roll about the optical axis, deg; null = no roll
  light_intensity_range: [2.0, 4.0]  # key light intensity, drawn per object
  light_elevation_range_deg: [10.0, 90.0]  # key light elevation, deg, drawn per object
  ambient_range: [0.3, 0.6]  # ambient light intensity, drawn per object
  fill_lights: 0  # up to this many dimmer directional fill lights per object (0 to N drawn)
  gloss_p: 0.0  # share of objects rendered glossy (half of them metallic); pyrender only
  antialias: false  # pyrender 4x MSAA / Workbench 8 samples; off: ~2.5x faster on CPU GL, RGB edges match the mask
  save_depth: true  # store 16-bit depth PNGs (millimetres); pack carries them to the surface-point targets of L_geo
  workers: 0  # render processes; 0 = cores
  executor: pool  # pool: processes on this machine; ray: one Ray task per object (README: Rendering on a Ray cluster)
  ray_address: null  # ray: null starts a local Ray; auto or HOST:PORT joins a cluster
  ray_cpus_per_task: 1.0  # Ray CPUs per object task
  ray_gpus_per_task: 0.0  # Ray GPUs per object task (Cycles on GPUs)
  ray_max_retries: 3  # retries of a task whose worker died
  seed: 0  # seed of the cameras and lights
  max_faces: 1000000  # objects above are rejected
  png_compression: 1  # cv2 PNG level
  blender:
    engine: workbench  # workbench: fast rasteriser, studio lighting | cycles: path tracing on blender.device
    samples: 16  # Cycles samples per pixel
    denoise: false  # Cycles OpenImageDenoise
    max_bounces: 4  # Cycles light bounces
    threads: 0  # threads of one Blender process; 0 = Blender's choice
    device: auto  # Cycles: auto (a GPU Blender sees, else CPU), cpu, cuda, optix, hip

split:
  seed: 0  # seed of the unseen categories' draw and the validation objects
  test_categories: []  # held-out (unseen) categories; [] = draw test_category_count of them
  test_category_count: 3  # unseen categories drawn when test_categories is empty
  train_only_categories: [assembly, blob, vessel, solid]  # never unseen: training diversity, not categories
  val_fraction: 0.1  # share of each seen category's objects held out for validation
  train_objects_per_category: 1  # training objects kept per seen category (after val; not the train-only ones); 0 = all

pack:
  seed: 0  # seed of the pair selection and the fixed test/val perturbations
  max_pair_angle_deg: 90.0  # largest relative rotation of a pair, deg
  min_mask_px: 25  # smallest object mask of a view in a pair, px
  train_pairs_per_object: 12  # training pairs drawn per object
  eval_pairs_per_object: 12  # validation and test pairs drawn per object
  shard_mb: 64.0  # target size of one views shard, MB (whole objects per shard)
  image_codec: lz4  # view crops: lz4 (raw RGBA in an LZ4 frame; decodes 9x faster than PNG, 1.6x its size) | png
  background_dir: null  # folder of background images for the test/val pairs; null = synthetic backgrounds

model:
  image_size: 64  # square input size in pixels (multiple of patch_size)
  patch_size: 16  # ViT patch size, px (power of two: the decoder upsamples by it)
  canonical_inplane: true  # turn each input so its mean shading gradient points down (bright side below); folded into dR
  mask_input: true  # the network reads the object mask: RGB outside it zeroed, the mask a fourth input channel
  patch_embed: conv  # conv: stride-2 conv stem | linear: one linear patch projection (ViT, CroCo weights)
  embed_dim: 128  # token width C, shared by all modules
  depth: 2  # backbone transformer blocks
  num_heads: 4  # backbone attention heads
  mlp_ratio: 4.0  # hidden width of every MLP / embed_dim
  rope_base: 100.0  # RoPE frequency base (CroCo v2 uses RoPE100)
  backbone_weights: null  # local CroCo checkpoint for the backbone; None = random init
  interaction_depth: 0  # feature interaction blocks L (self-attn, cross-attn, MLP)
  interaction_heads: 4  # feature interaction attention heads
  keypoints: dense  # dense: every patch (ablation "dense") | learned: learned queries (paper) | random
  n_kpt: 48  # number of keypoints N_kpt (ignored for keypoints=dense)
  keypoint_depth: 4  # keypoint blocks (cross-attn to patches, self-attn, FFN)
  keypoint_heads: 4  # keypoint attention heads
  keypoint_tau: 0.1  # temperature of the cosine-similarity heatmap softmax
  splat_sigma: 0.15  # Gaussian splat sigma in [0, 1] image units
  decoder_dim: 64  # channels of the first upsampling stage (halved per stage, min 16)
  correspondence_depth: 1  # correspondence blocks on the tokens (RoPE self-attn, RoPE cross-attn, MLP)
  correspondence_heads: 4  # correspondence attention heads
  self_attention: true  # self-attention among query keypoints (ablation 'w/o Self')
  cross_attention: true  # cross-attention to reference keypoints (ablation 'w/o Cross')
  regression: correspondence  # 3D correspondences + wSVD (paper) | dense: mean of keypoint 6Ds | global: pooled 6D
  confidence: true  # predict per-keypoint confidence c (False: c = 1, ablation)
  svd_gradient_floor: 0.05  # floor of the singular-value sums in the wSVD gradient (H has unit norm)
  svd_centre: true  # points=match: wSVD about the weighted centroids of the two point sets, not the origin
  points: match  # ray: normalise([x, y, pseudo-depth]) (paper) | match: x^R a dual-softmax match of reference points
  match_grid: 8  # cells per side of the correspondence grid on the conv stem's finer map; 0 = the token grid
  fine_depth: 2  # blocks of self-attn among the query cells and cross-attn to the reference cells (match_grid > 0)
  cross_rope: true  # RoPE on both sides of every cross-attention between the two images; false: no positions
  cell_position: true  # a sinusoidal code of each cell's (u, v) in its feature; false: appearance and context alone
  match_tau: 0.05  # temperature of the cosine match logits (points=match)
  keypoint_encoder: true  # add an MLP embedding of keypoint (u, v) to its feature before correspondence (SuperGlue)
  pe_freqs: 6  # sinusoidal frequencies of PE(x^Q) fed to the reference-point MLP
  test_time_views: mirror_swap  # inference: given | swap (+ reference as query) | mirror_swap (+ both mirrored): mean
  triangulate_iters: 2  # points=match: rounds of re-solving dR on depths triangulated from dR; 0 = the wSVD alone
  triangulate_prior: 0.1  # weight of the monocular depths against the triangulation
  triangulate_train: true  # training too: L_rot on the triangulated dR (the solver inference uses)

loss:
  pts_weight: 1.0  # weight of L_pts (3D keypoint loss)
  rec_weight: 0.0  # weight of L_rec (reconstruction, per image); 0 = no decoder
  rot_weight: 2.0  # weight of L_rot (L1 on 6D)
  mask_weight: 10.0  # weight of L_mask (BCE); 0 = ablation without mask loss
  alpha: 0.3  # confidence regulariser alpha in c e - alpha log c
  rec_pixel_weight: 5.0  # lambda_1: masked pixel MSE inside L_rec
  rec_perceptual_weight: 1.0  # lambda_2: VGG19 perceptual term inside L_rec
  vgg_weights: null  # local VGG19 state dict (torchvision key names); None = no perceptual term
  geometry_weight: 10.0  # weight of L_geo: x^Q, x^R against the rendered surface points (points=match, save_depth)
  match_weight: 10.0  # weight of L_match: NLL of the match probabilities at the rendered correspondences
  match_radius: 0.15  # world units within which a moved query surface point matches a reference keypoint
  both_directions: true  # training: each image of a pair acts as query; false: the query alone (about 0.7x a step)

train:
  seed: 0  # seed of the weights, the sample order and the augmentations
  epochs: 4  # passes over the training pairs
  batch_size: 16  # pairs per step per process
  optimizer: adamw  # adamw | adam
  lr: 0.001  # peak learning rate
  weight_decay: 0.05  # weight decay (not on norms, biases and embeddings)
  schedule: cosine  # cosine: linear warm-up, then cosine to 0 | step: x step_gamma every step_epochs | constant
  warmup_steps: 100  # linear learning-rate warm-up, steps
  step_epochs: 200  # schedule=step: epochs between the learning-rate drops
  step_gamma: 0.1  # schedule=step: factor of each drop
  grad_clip: 1.0  # max gradient norm; 0 = off
  workers: 0  # DataLoader workers
  augment_inplane_p: 0.5  # per image: chance of an in-plane turn U[-180, 180] deg, folded into dR
  augment_background_p: 0.5  # per image: chance of a random background behind the mask
  augment_residual_turn_p: 0.3  # per pair: chance the query turns again after its canonical turn, folded into dR
  augment_residual_turn_deg: 180.0  # the residual turn's range U[-deg, deg], deg
  device: auto  # auto (CUDA if available, else CPU) | cpu | cuda
  amp: false  # bfloat16 autocast on CUDA
  compile: auto  # torch.compile the training step: auto (runs of 10000 steps or more) | always | never
  deterministic: true  # deterministic torch algorithms
  log_every_steps: 10  # steps between training-loss log lines (dvclive)
  max_steps: 0  # stop after this many steps; 0 = all epochs
  val_pairs_per_epoch: 1024  # validation pairs (evenly spaced) scored after every epoch; 0 = all

evaluate:
  seed: 0  # RANSAC seed of the SIFT baseline
  thresholds_deg: [15.0, 30.0]  # accuracy thresholds (Acc@t), deg
  angle_bin_deg: 15.0  # width of the ground-truth angle bins of the per-angle breakdown and plots, deg
  baselines: [identity, canonical, sift]  # canonical: identity between the canonically turned images
  val_baselines: [identity, canonical]  # the baselines scored on the validation pairs
  workers: 0  # processes of the SIFT baseline (the same answers for any number); 0 = one per core
  compare_models: []  # further model files (e.g. a `global` ablation) scored on the same pairs
  linemod:  # LINEMOD in BOP format (README: Real images); off while root is null
    root: null  # the BOP dataset folder, e.g. /data/bop/lm
    split: test  # BOP split folder under root
    objects: [cat, benchvise, cam, driller, duck]  # the paper's five unseen objects; names or BOP ids as text
    pairs_per_object: 1000  # pairs drawn per object
    max_pair_angle_deg: 90.0  # after zeroing each camera's in-plane (first ZXZ Euler) angle
    seed: 0  # seed of the pair draw
    background: keep  # keep: the photo around the object | black: zero outside the mask
  co3d:  # CO3D v2 (README: Real images); off while root is null
    root: null  # the folder holding <category>/frame_annotations.jgz
    categories: [ball, book, couch, frisbee, hotdog, kite, remote, sandwich, skateboard, suitcase]  # RelPose++ unseen
    pairs_per_sequence: 10  # frame pairs drawn per sequence
    sequences_per_category: 0  # 0 = every sequence
    seed: 0  # seed of the pair draw
    background: keep  # keep: the photo around the object | black: zero outside the mask
  mesh_sets:  # extra mesh sets scored without retraining (stage eval_sets), each a section of metrics/eval.json
    - name: dev_pybullet  # the development set: pybullet 3.2.7's bundled meshes (rocks, duck, bunny, lego, trays)
      source: pybullet_data
      views_per_object: 24  # views rendered per object (absent: render.views_per_object)
      pairs_per_object: 48  # test pairs per object (absent: pack.eval_pairs_per_object)
    - name: test_plain  # the unseen test objects again, one flat colour each (split.seed 0 draws these categories)
      source: procedural
      categories: [lamp, mug, teapot]
      objects_per_category: 60
      seed: 0
      appearance: {parts: 0.0, plain: 1.0}

gate:  # regression gate of scheduled retraining: python -m pipeline.stages.gate
  baseline: reference/baseline_eval.json  # committed reference metrics
  split: test  # the split of metrics/eval.json compared
  method: sacpose  # the method of metrics/eval.json compared
  max_mae_increase_deg: 3.0  # largest allowed rise of the mean angular error over the baseline, deg
  max_acc30_drop: 0.05  # largest allowed fall of Acc@30 below the baseline (a fraction of the pairs)
