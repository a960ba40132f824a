import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import pipeline  # noqa: E402,F401  before numpy: in-process stages then compute what the stage processes do


@pytest.fixture
def repo_root() -> Path:
    return ROOT


# Under pytest-xdist (make test: one worker per core) each worker gets its share of the cores, so
# torch's threads in the workers and in the stages they start do not oversubscribe them.
if os.environ.get("PYTEST_XDIST_WORKER"):
    _threads = str(max(1, (os.cpu_count() or 1) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))))
    # TORCHINDUCTOR_COMPILE_THREADS: inductor's pool of compile processes (one per core by default)
    # costs more than it saves on a core's share: the cold compile test 119 against 160 CPU-s
    for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "TORCHINDUCTOR_COMPILE_THREADS"):
        os.environ.setdefault(_name, _threads)

# The modules that take minutes, first: `--dist loadfile` hands files out in collection order, so
# these start at once on different workers instead of one of them ending the run alone (on a fresh
# machine test_training.py's torch.compile starts with a cold cache: about a minute).
LONG_MODULES = ("test_retrain_workflow.py", "test_pipeline_e2e.py", "test_training.py", "test_render_ray.py")


def pytest_collection_modifyitems(config, items):
    def rank(item):
        name = item.path.name
        return LONG_MODULES.index(name) if name in LONG_MODULES else len(LONG_MODULES)
    items.sort(key=rank)  # stable: the rest keep their order
