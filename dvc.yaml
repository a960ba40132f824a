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
