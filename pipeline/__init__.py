"""The DVC pipeline's own logic, by concern: mesh sets, rendering runs, pairs and shards, data formats,
evaluation; ``pipeline.stages`` holds the thin entry points that ``dvc.yaml`` runs.

Importing the package before numpy caps numpy's CPU dispatch below AVX-512 (``NPY_DISABLE_CPU_FEATURES``,
unless the environment sets it): numpy picks some float64 kernels by the CPU, and on an AVX-512 machine
their last bits differ, which changed the procedural meshes' bytes and so every stage's after them
(docs/results.md, thirtieth stop). Capped, an AVX-512 machine writes the bytes an AVX2 one does. A stage
whose numpy was imported first says so (:func:`pipeline.cli.start_stage`).
"""
import os as _os
import sys as _sys

# numpy 1.26's AVX-512 dispatch targets (and 2.x's SPR); a name this numpy does not know is ignored
NUMPY_DISABLED_CPU_FEATURES = "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"

if "numpy" not in _sys.modules:
    _os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", NUMPY_DISABLED_CPU_FEATURES)
