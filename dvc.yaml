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
      - render
    params:
      - render
    outs:
      # persist: DVC must not delete finished shards before a rerun, or an interrupted
      # render could not resume. Each shard carries a key (params digest, mesh sha256,
      # transform); the stage re-renders or deletes any shard whose key does not match.
      - data/views:
          persist: true
