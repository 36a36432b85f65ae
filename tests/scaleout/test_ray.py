"""The Ray backends of ``bevad collect`` and ``bevad score`` on a real local Ray cluster.

The fixture starts a head node with ``ray start --head`` on this machine's own IP (as a user's
cluster would be; Ray rewrites a loopback address to that IP before it connects, so a head bound
to 127.0.0.1 cannot be joined) and the code under test connects to its address; nothing reaches
beyond this machine.
"""

import dataclasses
import fcntl
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from ray._private.services import get_node_ip_address  # noqa: E402

from bevad.ray_cluster import RayUnavailableError, connect_ray  # noqa: E402
from bevad.world.collect import CollectConfig, CollectError, collect  # noqa: E402
from bevad.world.testing import SyntheticSource  # noqa: E402
from navsim_adapter.baselines import ConstantVelocityPlanner  # noqa: E402
from navsim_adapter.runner import score_scenes  # noqa: E402
from navsim_adapter.testing import agent, straight_scene  # noqa: E402

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A two-CPU Ray head on this machine; yields its address, stops it afterwards.

    `ray stop` stops every Ray on the machine, so pytest-xdist workers take turns: each holds a
    lock for as long as its cluster lives."""
    ray_bin = Path(sys.executable).with_name("ray")
    port = _free_port()
    host = get_node_ip_address()  # the address Ray's driver itself uses for this machine
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}
    env.pop("RAY_ADDRESS", None)
    start = [str(ray_bin), "start", "--head", f"--node-ip-address={host}", f"--port={port}"]
    start += ["--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"]
    with open(Path(tempfile.gettempdir()) / "bevad-ray-tests.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        try:
            done = subprocess.run(start, env=env, capture_output=True, text=True, timeout=300)
            assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
            if ray.is_initialized():  # another test's session in this process: use our cluster
                ray.shutdown()
            yield f"{host}:{port}"
        finally:
            if ray.is_initialized():
                ray.shutdown()
            stop = [str(ray_bin), "stop", "--force"]
            subprocess.run(stop, env=env, capture_output=True, timeout=120)


def _cfg(out, **kw):
    base = dict(out=out, episodes=5, seed=7, width=64, height=32, progress=False)
    base.update(kw)
    return CollectConfig(**base)


def _files(d):
    return {p.name: p.read_bytes() for p in sorted(Path(d).glob("*.mcap*"))}


@pytest.fixture(scope="module")
def pool_logs(tmp_path_factory):
    out = tmp_path_factory.mktemp("pool")
    collect(_cfg(out, workers=2), SyntheticSource(num_frames=3))
    return out


def test_ray_collect_gives_the_process_pools_bytes(cluster, pool_logs, tmp_path):
    result = collect(_cfg(tmp_path, backend="ray", ray_address=cluster), SyntheticSource(3))
    assert [e.index for e in result.episodes] == [0, 1, 2, 3, 4]
    assert _files(tmp_path) == _files(pool_logs)
    # connected to the test's own head (Ray may spell the host as the machine's address)
    assert ray.get_runtime_context().gcs_address.endswith(":" + cluster.rsplit(":", 1)[1])


def test_a_ray_worker_killed_midway_is_retried_nothing_lost_or_doubled(
    cluster, pool_logs, tmp_path
):
    marker = tmp_path / "died.pid"
    out = tmp_path / "logs"
    source = SyntheticSource(3, die_once=(2, str(marker)))
    result = collect(_cfg(out, backend="ray", ray_address=cluster), source)
    assert marker.exists(), "the worker was supposed to die once"
    assert [e.index for e in result.episodes] == [0, 1, 2, 3, 4]  # each once
    assert _files(out) == _files(pool_logs)  # no .partial left, every log as without the crash


def test_a_worker_dead_beyond_its_retries_is_a_recorded_failure_and_rerun_completes_it(
    cluster, pool_logs, tmp_path
):
    marker = tmp_path / "died.pid"
    source = SyntheticSource(3, die_once=(1, str(marker)))
    cfg = _cfg(tmp_path, backend="ray", ray_address=cluster, ray_retries=0)
    first = collect(cfg, source)
    assert marker.exists()
    assert [f.index for f in first.failures] == [1]
    assert [e.index for e in first.episodes] == [0, 2, 3, 4]
    assert not (tmp_path / "episode_000001.mcap").exists()
    # the rerun collects exactly the failed episode; the files end as an undisturbed run's
    second = collect(_cfg(tmp_path, backend="ray", ray_address=cluster), source)
    assert [e.skipped for e in second.episodes] == [True, False, True, True, True]
    assert not second.failures
    assert {k: v for k, v in _files(tmp_path).items() if k.endswith(".mcap")} == _files(pool_logs)


def test_ray_resume_skips_complete_logs(cluster, pool_logs, tmp_path):
    for name in ("episode_000000.mcap", "episode_000003.mcap"):
        shutil.copy(pool_logs / name, tmp_path / name)
    result = collect(_cfg(tmp_path, backend="ray", ray_address=cluster), SyntheticSource(3))
    assert [e.skipped for e in result.episodes] == [True, False, False, True, False]
    assert _files(tmp_path) == _files(pool_logs)


def _scenes():
    out = []
    for i in range(12):
        speed = 2.0 + i
        agents = [agent("car", x=12.0 + 2 * i)] if i % 3 == 0 else []
        scene = straight_scene(speed, agents, token=f"s{i:02d}")
        out.append(dataclasses.replace(scene, log_name=f"log{i % 4}"))
    return out


def test_ray_scoring_equals_the_process_pool(cluster):
    scenes = _scenes()
    kw = dict(planner=ConstantVelocityPlanner(), chunk_size=2, progress=False)
    local = score_scenes(scenes, workers=1, **kw)
    pool = score_scenes(scenes, workers=2, **kw)
    on_ray = score_scenes(scenes, backend="ray", ray_address=cluster, **kw)
    assert [r["token"] for r in on_ray] == [s.token for s in scenes]
    for a, b, c in zip(local, pool, on_ray, strict=True):
        assert a.keys() == c.keys()
        for k in a:
            if isinstance(a[k], float):
                np.testing.assert_equal(a[k], c[k])
                np.testing.assert_equal(a[k], b[k])
            else:
                assert a[k] == b[k] == c[k], k


def test_bevad_score_cli_on_ray(cluster, tmp_path, capsys):
    from bevad.cli import main
    from navsim_adapter.scene_io import save_scenes

    path = save_scenes(_scenes(), tmp_path / "s.scenes.pkl")
    args = ["score", "--scenes", str(path), "--planner", "constant_velocity", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "p.csv"), "--workers", "2"]) == 0
    ray_args = ["--backend", "ray", "--ray-address", cluster, "--out", str(tmp_path / "r.csv")]
    assert main([*args, *ray_args]) == 0
    assert (tmp_path / "p.csv").read_text() == (tmp_path / "r.csv").read_text()


def test_an_unreachable_cluster_is_a_clear_error_not_a_hang(monkeypatch, tmp_path):
    # Ray alone retries such an address for about twelve minutes; one try here (shortened
    # further by Ray's own timeouts so the test is quick)
    monkeypatch.setenv("RAY_py_gcs_connect_timeout_s", "5")
    monkeypatch.setenv("RAY_gcs_rpc_server_connect_timeout_s", "2")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    if ray.is_initialized():
        ray.shutdown()
    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    with pytest.raises(RayUnavailableError, match=r"127\.0\.0\.1:\d+.*loopback.*--node-ip-address"):
        connect_ray(address, num_cpus=1)
    assert not ray.is_initialized()
    with pytest.raises(CollectError, match="could not connect to the Ray cluster"):
        collect(_cfg(tmp_path, backend="ray", ray_address=address), SyntheticSource(2))
    assert not list(tmp_path.glob("*.mcap*"))  # nothing written
