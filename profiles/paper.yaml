# The `paper` profile: the paper's model and schedule, for a GPU machine.
# A profile lists only the keys it changes from params.yaml (the one place of every default).
# Use it through params.yaml, so DVC tracks every value a stage reads:
#   dvc exp run $(python -m pipeline.profile profiles/paper.yaml)     # an experiment: -S key=value each
#   python -m pipeline.profile profiles/paper.yaml --write params.yaml && dvc repro
# A key params.yaml does not have is an error (pipeline.params.apply_profile).

meshes:
  objects_per_category: 200  # a larger set for a GPU run
  assemblies: 0  # the paper trains on real categories only (the CPU default adds 2200 random assemblies)
  shape_families: {blob: 0, vessel: 0, solid: 0}  # nor the CPU default's 800 object-like family objects

split:
  train_objects_per_category: 0  # every object of a seen category trains (the CPU default keeps 1)

render:
  backend: blender
  image_size: 512  # the protocol renders RGBA 512x512
  antialias: true
  save_depth: false  # no depth-supervised loss below
  blender:
    engine: cycles
    samples: 128  # Cycles samples per pixel (the protocol's 128 spp)

pack:
  train_pairs_per_object: 24

model:
  image_size: 224  # CroCo v2 ViT-B/16 shapes (the paper)
  canonical_inplane: false  # the paper feeds the images as they are
  mask_input: false  # RGB alone: CroCo's patch projection reads three channels
  patch_embed: linear  # one linear patch projection, as CroCo (its weights need it)
  embed_dim: 768
  depth: 12
  num_heads: 12
  interaction_depth: 3  # feature interaction blocks L
  interaction_heads: 8
  keypoints: learned  # learned queries (paper)
  decoder_dim: 256
  correspondence_depth: 4
  correspondence_heads: 8
  svd_gradient_floor: 1.0e-06  # the paper's plain SVD gradient
  points: ray  # the paper's x^Q = normalise([x, y, pseudo-depth])
  keypoint_encoder: false  # the paper has none (the CPU default adds one: RoPE alone puts no position into the values)
  match_grid: 0  # correspondences between the keypoints themselves (the CPU default matches on the stem's finer map)
  test_time_views: given  # one pass, as the paper scores (the CPU default averages four answers)

loss:
  rec_weight: 1.0  # the paper's L_rec (the CPU default drops it)
  geometry_weight: 0.0  # not in the paper
  match_weight: 0.0  # not in the paper

train:
  epochs: 400  # paper: Adam 2e-4, x0.1 every 200 epochs, batch 80
  batch_size: 80
  optimizer: adam
  lr: 0.0002
  weight_decay: 0.0
  schedule: step
  workers: 8
  device: cuda
  amp: true
  deterministic: false
