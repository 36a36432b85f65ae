"""How ``bevad collect`` feeds its workers (issue 19): longest episodes first, forked workers
from a torch-free parent, and the logs still byte for byte those of one worker."""

import os
import subprocess
import sys
import textwrap

from bevad.world.collect import EpisodeTask, longest_first
from bevad.world.testing import SyntheticSource


class _Costed:
    def __init__(self, costs):
        self.costs = costs

    def cost(self, task):
        return self.costs[task.index]


def _tasks(n):
    return [EpisodeTask(i, seed=i) for i in range(n)]


def test_longest_first_orders_by_cost_and_keeps_ties_in_plan_order():
    order = longest_first(_tasks(5), _Costed([10, 40, 10, 70, 40]))
    assert [t.index for t in order] == [3, 1, 4, 0, 2]
    # a source without cost keeps its plan
    assert [t.index for t in longest_first(_tasks(3), SyntheticSource())] == [0, 1, 2]


def test_world_source_cost_is_the_planned_route_length():
    from bevad.world.collect import WorldSource
    from bevad.world.maps import make_map
    from bevad.world.path import RoutePath

    source = WorldSource()
    task = source.plan(3, None, 0, None)[2]
    x = task.spec
    route = RoutePath(make_map(x.map_id), x.route_lanes, x.start_s, x.end_s, x.change_at)
    assert source.cost(task) == route.length > 10.0


_SCRIPT = textwrap.dedent(
    """
    import hashlib, sys, tempfile
    from pathlib import Path
    from bevad.world import collect as C
    from bevad.world.testing import SyntheticSource

    class Varied(SyntheticSource):
        # episodes of different lengths; cost() says which are long (the reverse of the plan)
        def run(self, task, cameras):
            self.num_frames = 2 + task.index % 3
            return super().run(task, cameras)

        def cost(self, task):
            return task.index

    from bevad.pools import fork_is_safe
    assert fork_is_safe(), "a native thread runs in this process"
    assert C._mp_context().get_start_method() == "fork"
    digests = []
    for workers in (1, 2):
        out = Path(tempfile.mkdtemp())
        cfg = C.CollectConfig(out=out, episodes=5, seed=3, width=32, height=16,
                              workers=workers, progress=False)
        result = C.collect(cfg, Varied())
        assert [e.index for e in result.episodes] == [0, 1, 2, 3, 4], result
        assert [e.frames for e in result.episodes] == [2, 3, 4, 2, 3]
        digests.append({p.name: hashlib.sha256(p.read_bytes()).hexdigest()
                        for p in sorted(out.glob("*.mcap"))})
    assert digests[0] == digests[1] and len(digests[0]) == 5
    assert "torch" not in sys.modules, "the collection path imported torch"
    print("ok")
    """
)


def test_forked_workers_longest_first_write_the_same_logs_without_torch():
    """A fresh process (as the CLI): collecting imports no torch, so the pool forks; with the
    episodes submitted longest first the logs equal one worker's byte for byte."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("ok")
