"""The drop01_s1 probe: scripts/probe.py with dropout on the hidden layer of every Mlp (training only).

Not in the model (level with the default over the whole schedule: docs/probes.md, eleventh stop), so
the probe patches ``sacpose.attention.Mlp.forward`` before the model is built. From the repository root:

    DROPOUT_P=0.1 python docs/probes/patches/mlp_dropout_probe.py --name drop01_s1 --steps 7113 \
        --eval-every 2371 --threads 1 --shards data/shards -S train.seed=1
"""
import os
import runpy
import sys
from pathlib import Path

import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
import sacpose.attention as attention  # noqa: E402

P = float(os.environ.get("DROPOUT_P", "0.1"))


def forward(self, x):
    return self.fc2(F.dropout(self.act(self.fc1(x)), P, self.training))


attention.Mlp.forward = forward
sys.argv = [str(ROOT / "scripts/probe.py")] + sys.argv[1:]
runpy.run_path(str(ROOT / "scripts/probe.py"), run_name="__main__")
