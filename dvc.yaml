# The pipeline: meshes -> render -> split -> pack -> train -> evaluate.
# Each stage lists the code it runs, the params keys it reads and the outputs it writes,
# so `dvc repro` reruns exactly the stages a change affects.
stages:
  meshes:
    cmd: python -m pipeline.meshes
    deps:
      - pipeline/meshes.py
      - pipeline/meshsets.py
      - pipeline/procedural.py
    params:
      - meshes
    outs:
      - data/meshes
  render:
    cmd: python -m pipeline.render
    deps:
      - data/meshes
      - pipeline/render.py
      - pipeline/views.py
      - pipeline/executors.py
      - render
    params:
      - render
    outs:
      # persist: DVC must not delete finished shards before a rerun, or an interrupted
      # render could not resume. Each shard carries a key (params digest, mesh sha256,
      # transform); the stage re-renders or deletes any shard whose key does not match.
      - data/views:
          persist: true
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
      # persist + no cache: a rerun after an interruption resumes from the last epoch
      - models/checkpoints:
          persist: true
          cache: false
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
      - sacpose
    params:
      - evaluate
      - pack.seed
      - train.batch_size
      - train.device
    outs:
      - metrics/predictions.parquet
      - metrics/plots:
          cache: false
    metrics:
      - metrics/eval.json:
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
    params:
      - evaluate.seed
      - train.log_every_steps
    outs:
      - reports:
          cache: false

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
