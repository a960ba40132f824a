"""`torchrun --nnodes 2` through the c10d rendezvous: two nodes of one process each.

Each "node" is a folder of its own with its own copy of ``data/shards`` (what ``dvc pull
data/shards`` gives a real node) and its own torchrun agent; both agents meet at the
rendezvous endpoint 127.0.0.1:29400 inside a loopback-only network namespace, exactly as
two machines would meet at HOST:PORT. After a few DDP steps of a tiny model every rank
logs its weights' sha256; they must agree with each other and with the model rank 0 saved.
"""
from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys

import pytest
import torch
import yaml

import netns
from synthetic_views import build_packed
from tests.dvc_stages import stage_argv
from tests.tiny import tiny_params_sections

pytestmark = [pytest.mark.slow, pytest.mark.skipif(netns.loopback_only_problem() is not None,
                                                   reason=str(netns.loopback_only_problem()))]
TINY = {
    **tiny_params_sections(),
    "train": {"epochs": 1, "batch_size": 2, "max_steps": 4, "warmup_steps": 0, "log_every_steps": 1,
              "workers": 0},
}
ENDPOINT = "127.0.0.1:29400"  # the namespace is private: no other process holds this port


def torchrun(node: str) -> str:
    return (f"cd {node} && {sys.executable} -m torch.distributed.run --nnodes 2 --nproc_per_node 1 "
            f"--rdzv-backend c10d --rdzv-endpoint {ENDPOINT} --rdzv-id multinode-test --local-addr 127.0.0.1 "
            f"{shlex.join(stage_argv('train')[1:])} --params params.yaml > train.log 2>&1")


def test_two_nodes_through_c10d_end_with_identical_weights(tmp_path):
    from pipeline.params import load_params
    from pipeline.stages.train import build_model
    from sacpose.training import weights_digest

    nodes = [tmp_path / "node0", tmp_path / "node1"]
    build_packed(nodes[0] / "data", size=48, depth=True)  # as render.save_depth: true writes them
    shutil.copytree(nodes[0] / "data", nodes[1] / "data")  # every node pulls the same shards
    for node in nodes:
        (node / "params.yaml").write_text(yaml.safe_dump(TINY))
    script = f"({torchrun(nodes[0])}) & a=$!; ({torchrun(nodes[1])}) & b=$!; wait $a; ra=$?; wait $b; exit $((ra | $?))"
    done = subprocess.run(netns.wrap(["sh", "-c", script]), capture_output=True, text=True, timeout=300,
                          env=netns.environment(GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1"))
    logs = [(node / "train.log").read_text() for node in nodes]
    assert done.returncode == 0, done.stderr + "\n".join(log[-4000:] for log in logs)
    digests = {}
    for log in logs:
        for rank, world, digest in re.findall(r"rank (\d) of (\d) \(\S+\): weights sha256 (\w+)", log):
            assert world == "2"
            digests[int(rank)] = digest
    assert set(digests) == {0, 1}, logs  # one rank on each node
    assert digests[0] == digests[1]
    assert "weights identical on all 2 ranks" in "".join(logs)
    written = [node / "models" / "sacpose.pt" for node in nodes if (node / "models" / "sacpose.pt").exists()]
    assert len(written) == 1  # only rank 0 writes the model, on whichever node the rendezvous made rank 0
    model = build_model(load_params(nodes[0] / "params.yaml"))
    initial = weights_digest(model)
    model.load_state_dict(torch.load(written[0], weights_only=False)["model"])
    assert weights_digest(model) == digests[0] != initial  # it trained, and rank 0 saved those weights
