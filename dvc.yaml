# The pipeline: meshes -> split -> render -> pack -> train -> evaluate -> report.
# Each stage lists the code it runs, the params keys it reads and the outputs it writes,
# so `dvc repro` reruns exactly the stages a change affects. Every path is declared once, in
# `paths` below; each stage's command passes its paths to the stage (no stage script names one).
# tests/test_stage_deps.py fails when a stage's deps miss a file of its import closure.
vars:
  - paths:
      meshes: data/meshes
      views: data/views
      views_work: data/views.work
      split: data/split.json
      shards: data/shards
      model: models/sacpose.pt
      checkpoint: models/checkpoints/last.pt
      live: dvclive
      train_summary: metrics/train.json
      eval: metrics/eval.json
      headline: metrics/headline.json
      eval_breakdown: metrics/eval_breakdown.json
      predictions: metrics/predictions.parquet
      plots: metrics/plots
      reports: reports
      eval_sets: data/eval_sets
      eval_sets_work: data/eval_sets.work

stages:
  meshes:
    cmd: python -m pipeline.stages.meshes --out ${paths.meshes}
    deps:
      # the team's mesh sets (meshes.source: meshsets/<set>): hashed, so a new or edited mesh reruns
      - meshsets
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/formats/__init__.py
      - pipeline/formats/views_release.py
      - pipeline/inert.py
      - pipeline/meshsets/__init__.py
      - pipeline/meshsets/index.py
      - pipeline/meshsets/loading.py
      - pipeline/meshsets/objaverse.py
      - pipeline/meshsets/procedural.py
      - pipeline/meshsets/sources.py
      - pipeline/pairs/__init__.py
      - pipeline/pairs/shards.py
      - pipeline/params.py
      - pipeline/rendering/__init__.py
      - pipeline/rendering/tasks.py
      - pipeline/rendering/units.py
      - pipeline/rendering/views.py
      - pipeline/seeds.py
      - pipeline/stages/meshes.py
      - render/__init__.py
      - render/base.py
      - render/camera.py
      - render/config.py
      - render/contact_sheet.py
      - render/egl.py
      - render/lighting.py
      - render/pyrender_backend.py
      - sacpose/__init__.py
      - sacpose/config.py
      - sacpose/image_geometry.py
    params:
      - meshes
    outs:
      - ${paths.meshes}
  render:
    # Renders into data/views.work (not a DVC output: kept between runs, so an interrupted render
    # resumes and added objects render alone) and publishes data/views from it as hard links.
    # Renders only the split's objects (--split): a new split renders just the objects it adds.
    cmd: python -m pipeline.stages.render --index ${paths.meshes}/index.parquet --split ${paths.split} --out ${paths.views} --work ${paths.views_work}
    deps:
      - ${paths.meshes}
      - ${paths.split}
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/formats/__init__.py
      - pipeline/formats/views_release.py
      - pipeline/inert.py
      - pipeline/meshsets/__init__.py
      - pipeline/meshsets/index.py
      - pipeline/meshsets/loading.py
      - pipeline/meshsets/objaverse.py
      - pipeline/meshsets/splits.py
      - pipeline/pairs/__init__.py
      - pipeline/pairs/shards.py
      - pipeline/params.py
      - pipeline/rendering/__init__.py
      - pipeline/rendering/executors.py
      - pipeline/rendering/run.py
      - pipeline/rendering/tasks.py
      - pipeline/rendering/units.py
      - pipeline/rendering/views.py
      - pipeline/seeds.py
      - pipeline/stages/render.py
      - render
      - sacpose/__init__.py
      - sacpose/config.py
      - sacpose/image_geometry.py
    params:
      - render
    outs:
      # No persist: the run cache restores only stages without persistent outputs. Each
      # shard carries a key (params digest, mesh sha256, transform); the stage re-renders or
      # deletes any shard in the work folder whose key does not match.
      - ${paths.views}
  split:
    cmd: python -m pipeline.stages.split --index ${paths.meshes}/index.parquet --out ${paths.split}
    deps:
      - ${paths.meshes}/index.parquet
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/inert.py
      - pipeline/meshsets/__init__.py
      - pipeline/meshsets/index.py
      - pipeline/meshsets/splits.py
      - pipeline/params.py
      - pipeline/seeds.py
      - pipeline/stages/split.py
      - render/__init__.py
      - render/config.py
      - sacpose/__init__.py
      - sacpose/config.py
    params:
      - split
    outs:
      - ${paths.split}
  pack:
    cmd: python -m pipeline.stages.pack --views ${paths.views} --split ${paths.split} --out ${paths.shards}
    deps:
      - ${paths.views}
      - ${paths.split}
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/inert.py
      - pipeline/meshsets/__init__.py
      - pipeline/meshsets/splits.py
      - pipeline/pairs/__init__.py
      - pipeline/pairs/augment.py
      - pipeline/pairs/packing.py
      - pipeline/pairs/selection.py
      - pipeline/pairs/shards.py
      - pipeline/params.py
      - pipeline/seeds.py
      - pipeline/stages/pack.py
      - render/__init__.py
      - render/config.py
      - sacpose/__init__.py
      - sacpose/config.py
      - sacpose/geometry.py
      - sacpose/image_geometry.py
    params:
      - pack
    outs:
      - ${paths.shards}
  train:
    cmd: >-
      python -m pipeline.stages.train --shards ${paths.shards} --split ${paths.split} --model ${paths.model}
      --checkpoint ${paths.checkpoint} --live ${paths.live} --summary ${paths.train_summary}
    deps:
      - ${paths.shards}/train
      - ${paths.shards}/val
      - ${paths.split}
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/inert.py
      - pipeline/pairs/__init__.py
      - pipeline/pairs/augment.py
      - pipeline/pairs/loader.py
      - pipeline/pairs/shards.py
      - pipeline/params.py
      - pipeline/stages/train.py
      - render/__init__.py
      - render/config.py
      - sacpose/__init__.py
      - sacpose/attention.py
      - sacpose/backbone.py
      - sacpose/checkpoint.py
      - sacpose/confidence.py
      - sacpose/config.py
      - sacpose/correspondence.py
      - sacpose/decoder.py
      - sacpose/fine_grid.py
      - sacpose/geometry.py
      - sacpose/heads.py
      - sacpose/image_geometry.py
      - sacpose/interaction.py
      - sacpose/keypoints.py
      - sacpose/losses.py
      - sacpose/mask_head.py
      - sacpose/metrics.py
      - sacpose/model.py
      - sacpose/perceptual.py
      - sacpose/preprocess.py
      - sacpose/rope.py
      - sacpose/training.py
    params:
      - model
      - loss
      - train
    outs:
      - ${paths.model}
      # models/checkpoints/ (resume after an interruption, fingerprinted by params and data)
      # is deliberately no output: a persistent output would keep the run cache from
      # restoring this stage on another machine. Nor is the model's provenance sidecar.
      - ${paths.live}/metrics.json  # every key dvclive logged; the metrics are the few below
    metrics:
      - ${paths.train_summary}:
          cache: false
    plots:
      - ${paths.live}/plots:
          cache: false
  eval_sets:
    # The extra mesh sets of evaluate.mesh_sets (the development set, the plain unseen objects ...),
    # rendered and packed as test pairs with the render: and pack: settings. The work folder (not an
    # output) keeps downloads, meshes and finished renders, so a new set renders alone.
    cmd: python -m pipeline.stages.eval_sets --out ${paths.eval_sets} --work ${paths.eval_sets_work}
    deps:
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/formats/__init__.py
      - pipeline/formats/views_release.py
      - pipeline/inert.py
      - pipeline/meshsets/__init__.py
      - pipeline/meshsets/index.py
      - pipeline/meshsets/loading.py
      - pipeline/meshsets/objaverse.py
      - pipeline/meshsets/procedural.py
      - pipeline/meshsets/pybullet.py
      - pipeline/meshsets/sources.py
      - pipeline/meshsets/splits.py
      - pipeline/meshsets/symmetry.py
      - pipeline/pairs/__init__.py
      - pipeline/pairs/augment.py
      - pipeline/pairs/packing.py
      - pipeline/pairs/selection.py
      - pipeline/pairs/shards.py
      - pipeline/params.py
      - pipeline/rendering/__init__.py
      - pipeline/rendering/executors.py
      - pipeline/rendering/run.py
      - pipeline/rendering/tasks.py
      - pipeline/rendering/units.py
      - pipeline/rendering/views.py
      - pipeline/seeds.py
      - pipeline/stages/eval_sets.py
      - render
      - sacpose/__init__.py
      - sacpose/config.py
      - sacpose/geometry.py
      - sacpose/image_geometry.py
    params:
      - evaluate.mesh_sets
      - render
      - pack
    outs:
      - ${paths.eval_sets}
  evaluate:
    cmd: >-
      python -m pipeline.stages.evaluate --shards ${paths.shards} --model ${paths.model} --metrics ${paths.eval}
      --headline ${paths.headline}
      --breakdown ${paths.eval_breakdown} --predictions ${paths.predictions} --plots ${paths.plots}
      --eval-sets ${paths.eval_sets}
    deps:
      - ${paths.eval_sets}
      - ${paths.model}
      - ${paths.shards}/test
      - ${paths.shards}/val
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/evaluation/__init__.py
      - pipeline/evaluation/real.py
      - pipeline/evaluation/scoring.py
      - pipeline/files.py
      - pipeline/formats/__init__.py
      - pipeline/formats/bop.py
      - pipeline/formats/co3d.py
      - pipeline/formats/real_views.py
      - pipeline/inert.py
      - pipeline/meshsets/__init__.py
      - pipeline/meshsets/procedural.py
      - pipeline/meshsets/symmetry.py
      - pipeline/pairs/__init__.py
      - pipeline/pairs/augment.py
      - pipeline/pairs/loader.py
      - pipeline/pairs/shards.py
      - pipeline/params.py
      - pipeline/seeds.py
      - pipeline/stages/evaluate.py
      - render/__init__.py
      - render/config.py
      - sacpose/__init__.py
      - sacpose/attention.py
      - sacpose/backbone.py
      - sacpose/baselines.py
      - sacpose/checkpoint.py
      - sacpose/confidence.py
      - sacpose/config.py
      - sacpose/correspondence.py
      - sacpose/decoder.py
      - sacpose/fine_grid.py
      - sacpose/geometry.py
      - sacpose/heads.py
      - sacpose/image_geometry.py
      - sacpose/interaction.py
      - sacpose/keypoints.py
      - sacpose/losses.py
      - sacpose/mask_head.py
      - sacpose/metrics.py
      - sacpose/model.py
      - sacpose/perceptual.py
      - sacpose/preprocess.py
      - sacpose/rope.py
      - sacpose/training.py
    params:
      - evaluate
      # the embedded set's looks, for the validation pairs per appearance mode (per_look)
      - meshes.source
      - meshes.lvis_annotations
      - meshes.seed
      - meshes.appearance
      - meshes.appearance_categories
      - pack.seed
      - train.batch_size
      - train.device
    # cache: false outputs other than metrics and plots keep DVC from saving a stage to the run
    # cache, so metrics/plots (committed to git) is declared a plot and reports/ is cached.
    # metrics: the model's numbers at a glance (headline.json), so `dvc metrics show` fits a
    # terminal line; every method's numbers (eval.json) and the per-category and per-angle-bin
    # ones are plain outputs beside the predictions.
    outs:
      - ${paths.eval}
      - ${paths.predictions}
      - ${paths.eval_breakdown}
    metrics:
      - ${paths.headline}:
          cache: false
    plots:
      - ${paths.plots}:
          cache: false
  report:
    cmd: >-
      python -m pipeline.stages.report --metrics ${paths.eval} --breakdown ${paths.eval_breakdown} --predictions ${paths.predictions} --plots ${paths.plots}
      --test-shards ${paths.shards}/test --live-plots ${paths.live}/plots/metrics --out ${paths.reports}
    deps:
      - ${paths.eval}
      - ${paths.eval_breakdown}
      - ${paths.predictions}
      - ${paths.plots}
      - ${paths.shards}/test
      - ${paths.live}/plots/metrics
      # code: the stage module's import closure (tests/test_stage_deps.py keeps it exact)
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/inert.py
      - pipeline/pairs/__init__.py
      - pipeline/pairs/augment.py
      - pipeline/pairs/loader.py
      - pipeline/pairs/shards.py
      - pipeline/params.py
      - pipeline/stages/report.py
      - render/__init__.py
      - render/config.py
      - sacpose/__init__.py
      - sacpose/config.py
      - sacpose/drawing.py
      - sacpose/geometry.py
      - sacpose/image_geometry.py
      - sacpose/preprocess.py
    params:
      - evaluate.seed
      - train.log_every_steps
    outs:
      - ${paths.reports}

# The trained model as a DVC artifact: `dvc artifacts get <repo> sacpose --stage prod` fetches the
# model of the version the retrain workflow promoted (GTO tags sacpose@vX.Y.Z and sacpose#prod#N).
artifacts:
  sacpose:
    path: models/sacpose.pt
    type: model
    desc: SAC-Pose relative rotation model trained on the pipeline's mesh set
    labels: [relative-pose, pytorch, "mesh-set:${meshes.source}"]

plots:
  - "Unseen categories: accuracy vs threshold":
      template: linear
      x: threshold_deg
      y:
        metrics/plots/accuracy_test.json: [sacpose, identity, canonical, sift]
  - "Unseen categories: mean error vs ground-truth angle":
      template: linear
      x: gt_angle_deg
      y:
        metrics/plots/error_vs_angle_test.json: [sacpose, identity, canonical, sift]
  - "Seen categories (val): accuracy vs threshold":
      template: linear
      x: threshold_deg
      y:
        metrics/plots/accuracy_val.json: [sacpose, identity, canonical]
