"""Multi-node DDP, simulated on one machine: two torchrun launchers (one process each) meet through
a c10d rendezvous on 127.0.0.1, exactly as two machines would; gloo carries the all-reduces over
loopback. Their losses equal one process's at the same global batch (``data.shards`` fixes the
data streams), checkpoints are written once, and resume works across the same topology."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).parent))
from conftest import MICRO

pytestmark = pytest.mark.slow

# Deterministic losses, so that equality isolates the data-parallel path: what draws from the
# global RNG per process (diffusion noise, dropout, ego-status dropout) or from a per-process
# generator (camera augmentation) is off; with it on, runs agree in distribution only.
DETERMINISTIC = [
    "policy.planner.kind=point", "policy.head.dropout=0", "policy.head.ego_dropout=0",
    "policy.detection.dropout=0", "data.augment=false", "val_every=0", "log_every=1",
]  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    return env


def _overrides(dataset, out, steps, batch):
    return [
        *MICRO, *DETERMINISTIC, f"data.dataset={dataset}", f"output_dir={out}", f"steps={steps}",
        f"data.batch_size={batch}", "data.shards=2", "log_samples=true", "device=cpu",
    ]  # fmt: skip


def _one_process(dataset, out, steps, *extra):
    cmd = [sys.executable, "-m", "recipes.train_il", *_overrides(dataset, out, steps, 4), *extra]
    done = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]


def _two_nodes(dataset, out, steps, *extra):
    """Two launchers, node ranks 0 and 1, one process each, global batch 2 x 2 = 4."""
    port = _free_port()
    launchers = []
    for node in (0, 1):
        cmd = [
            sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node", "1",
            "--node-rank", str(node), "--rdzv-backend", "c10d", "--rdzv-id", "bevad-test",
            "--rdzv-endpoint", f"127.0.0.1:{port}", "--local-addr", "127.0.0.1",
            "--max-restarts", "0",
            "-m", "recipes.train_il", *_overrides(dataset, out, steps, 2), *extra,
        ]  # fmt: skip
        log = open(Path(out).parent / f"{Path(out).name}_node{node}.log", "w")
        launchers.append((subprocess.Popen(cmd, env=_env(), stdout=log, stderr=log), log))
    for proc, log in launchers:
        try:
            assert proc.wait(timeout=900) == 0, Path(log.name).read_text()[-3000:]
        finally:
            log.close()


def _losses(run):
    """``{step: loss}`` of every logged step (the CSV logger's file for train/loss)."""
    (path,) = Path(run).rglob("train/loss.csv")
    rows = [line.split(",") for line in path.read_text().splitlines() if line.strip()]
    return {int(float(step)): float(value) for step, value in rows}


def _weights(run):
    last = Path(run, "checkpoints", "last").read_text().strip()
    return load_file(Path(run, "checkpoints", last, "pretrained_model", "model.safetensors"))


@pytest.fixture(scope="module")
def single(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("single") / "run"
    _one_process(tiny_dataset, out, 4)
    return out


def test_two_nodes_train_like_one_process_at_the_same_global_batch(single, tiny_dataset, tmp_path):
    two = tmp_path / "two"
    _two_nodes(tiny_dataset, two, 4)
    want, got = _losses(single), _losses(two)
    assert sorted(got) == sorted(want) == [1, 2, 3, 4]
    for step in want:
        assert got[step] == pytest.approx(want[step], rel=1e-5, abs=1e-6), step
    a, b = _weights(single), _weights(two)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-4, atol=1e-5, msg=k)
    # rank 0 alone writes checkpoints: one directory per saved step, one `last` pointer
    steps = sorted(p.name for p in (two / "checkpoints").iterdir() if p.is_dir())
    assert steps == sorted(p.name for p in (single / "checkpoints").iterdir() if p.is_dir())
    # each node drew from its own episodes, and together they drew what the one process drew
    seen = [(two / "logs" / f"samples_rank{r}.txt").read_text().splitlines() for r in (0, 1)]
    episodes = [{line.split()[1] for line in s} for s in seen]
    assert episodes[0] and episodes[1] and not episodes[0] & episodes[1]
    one = (single / "logs" / "samples_rank0.txt").read_text().splitlines()
    assert sorted(one) == sorted(seen[0] + seen[1])


def test_two_node_resume_continues_the_same_run(single, tiny_dataset, tmp_path):
    run = tmp_path / "cut"
    _two_nodes(tiny_dataset, run, 2)
    _two_nodes(tiny_dataset, run, 4, "--resume")
    want, got = _losses(single), _losses(run)
    assert sorted(got) == [1, 2, 3, 4]
    for step in want:
        assert got[step] == pytest.approx(want[step], rel=1e-5, abs=1e-6), step
