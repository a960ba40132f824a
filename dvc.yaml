# The pipeline: meshes -> render -> split -> pack -> train -> evaluate.
# Each stage lists the code it runs, the params keys it reads and the outputs it writes,
# so `dvc repro` reruns exactly the stages a change affects.
stages:
  meshes:
    cmd: python -m pipeline.meshes
    deps:
      # the team's mesh sets (meshes.source: meshsets/<set>): hashed, so a new or edited mesh reruns
      - meshsets
      - pipeline/meshes.py
      - pipeline/meshsets.py
      - pipeline/procedural.py
      - pipeline/objaverse.py
      - pipeline/views_release.py
    params:
      - meshes
    outs:
      - data/meshes
  render:
    # Renders into data/views.work (not a DVC output: kept between runs, so an interrupted render
    # resumes and added objects render alone) and publishes data/views from it as hard links.
    cmd: python -m pipeline.render --work data/views.work
    deps:
      - data/meshes
      - pipeline/render.py
      - pipeline/views.py
      - pipeline/executors.py
      - pipeline/views_release.py
      - render
    params:
      - render
    outs:
      # No persist: the run cache restores only stages without persistent outputs. Each
      # shard carries a key (params digest, mesh sha256, transform); the stage re-renders or
      # deletes any shard in the work folder whose key does not match.
      - data/views
  split:
    cmd: python -m pipeline.split
    deps:
      - data/meshes/index.parquet
      - pipeline/split.py
      - pipeline/splits.py
    params:
      - split
    outs:
      - data/split.json
  pack:
    cmd: python -m pipeline.pack
    deps:
      - data/views
      - data/split.json
      - pipeline/pack.py
      - pipeline/pairs.py
      - pipeline/shards.py
      - pipeline/augment.py
      - pipeline/splits.py
      - sacpose/preprocess.py
    params:
      - pack
    outs:
      - data/shards
  train:
    cmd: python -m pipeline.train
    deps:
      - data/shards/train
      - data/shards/val
      - pipeline/train.py
      - pipeline/loader.py
      - pipeline/augment.py
      - pipeline/shards.py
      - sacpose
    params:
      - model
      - loss
      - train
    outs:
      - models/sacpose.pt
      # models/checkpoints/ (resume after an interruption, fingerprinted by params and data)
      # is deliberately no output: a persistent output would keep the run cache from
      # restoring this stage on another machine.
    metrics:
      - dvclive/metrics.json:
          cache: false
    plots:
      - dvclive/plots:
          cache: false
  evaluate:
    cmd: python -m pipeline.evaluate
    deps:
      - models/sacpose.pt
      - data/shards/test
      - data/shards/val
      - pipeline/evaluate.py
      - pipeline/loader.py
      # real photographs (evaluate.linemod / evaluate.co3d): their readers and protocols. The
      # datasets themselves are params (their roots), not deps: DVC does not hash a user's download.
      - pipeline/real_eval.py
      - pipeline/bop.py
      - pipeline/co3d.py
      - pipeline/shards.py
      - sacpose
    params:
      - evaluate
      - pack.seed
      - train.batch_size
      - train.device
    # cache: false outputs other than metrics and plots keep DVC from saving a stage to the run
    # cache, so metrics/plots (committed to git) is declared a plot and reports/ is cached.
    outs:
      - metrics/predictions.parquet
    metrics:
      - metrics/eval.json:
          cache: false
    plots:
      - metrics/plots:
          cache: false
  report:
    cmd: python -m pipeline.report
    deps:
      - metrics/eval.json
      - metrics/predictions.parquet
      - data/shards/test
      - dvclive/plots/metrics
      - pipeline/report.py
      - pipeline/loader.py
      - pipeline/real_eval.py  # the paper's LINEMOD / CO3D rows shown beside the real-image sections
    params:
      - evaluate.seed
      - train.log_every_steps
    outs:
      - reports

plots:
  - "Unseen categories: accuracy vs threshold":
      template: linear
      x: threshold_deg
      y:
        metrics/plots/accuracy_test.json: [sacpose, identity, sift]
  - "Unseen categories: mean error vs ground-truth angle":
      template: linear
      x: gt_angle_deg
      y:
        metrics/plots/error_vs_angle_test.json: [sacpose, identity, sift]
  - "Seen categories (val): accuracy vs threshold":
      template: linear
      x: threshold_deg
      y:
        metrics/plots/accuracy_val.json: [sacpose, identity, sift]
