"""Right of way at junctions and merges, shared by traffic and the expert.

Every agent (a traffic vehicle or the ego) that wants to enter a lane connector asks
:meth:`RightOfWay.request`. Entry is granted when

* the connector's signal is green (or yellow and the agent cannot stop comfortably);
* at an all-way stop, the agent has stopped at the line and arrived before every agent waiting at
  a conflicting approach (first come, first served);
* no conflicting connector is occupied (committed to by another agent);
* no agent with priority is about to enter a conflicting connector. Within a signal phase (and
  at bends) straight beats right beats left; equal turns are ordered by id.

Granting commits the agent to the connector until it leaves it (:meth:`release`). Requests are
answered one at a time within a step, so two agents never enter conflicting connectors together.
Conflicts are connector pairs from different approaches whose centerlines cross, and any pair
that ends in the same lane (also two lanes of one approach merging into one).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Hashable

from bevad.world.lane_graph import RoadMap

__all__ = ["RightOfWay"]

_RANK = {"straight": 0, "right": 1, "left": 2, "none": 0}
YIELD_HORIZON = 4.0  # s: a priority agent this close to its line blocks a yielding one


class RightOfWay:
    """Junction bookkeeping for one episode.

    Args:
        road_map: the map whose intersections and signals are enforced.
    """

    def __init__(self, road_map: RoadMap):
        self.map = road_map
        self.conflicts: dict[int, set[int]] = defaultdict(set)
        self.yields_to: dict[int, set[int]] = defaultdict(set)
        lanes = road_map.lanes
        phase = {c: road_map.signals[h].phase for c, h in road_map.signal_of_connector.items()}
        for x in road_map.intersections.values():
            ids = x.connector_ids
            for i, a in enumerate(ids):
                la = lanes[a]
                for b in ids[i + 1 :]:
                    lb = lanes[b]
                    same_arm = (
                        lanes[la.predecessors[0]].roadblock_id
                        == lanes[lb.predecessors[0]].roadblock_id
                    )
                    merge = bool(set(la.successors) & set(lb.successors))
                    # lanes of one approach only conflict where they merge into one exit lane
                    if not (merge or (not same_arm and la.line.crosses(lb.line))):
                        continue
                    self.conflicts[a].add(b)
                    self.conflicts[b].add(a)
                    if x.control == "stop":
                        continue
                    if x.control == "signal" and phase.get(a) != phase.get(b):
                        continue
                    ka, kb = (_RANK[la.turn], a), (_RANK[lb.turn], b)
                    if ka > kb:
                        self.yields_to[a].add(b)
                    else:
                        self.yields_to[b].add(a)
        self.occupants: dict[int, set[Hashable]] = defaultdict(set)
        self.commit_of: dict[Hashable, int] = {}
        self.waiting: dict[int, dict[Hashable, float]] = defaultdict(dict)
        self.approach: dict[int, list[tuple[Hashable, float]]] = defaultdict(list)
        #: intersection id -> seconds added to the clock of its signals (scenarios retime lights)
        self.signal_shift: dict[int, float] = {}

    def head_state(self, head_id: int, t: float) -> str:
        """State of signal head ``head_id`` at time ``t`` (with this episode's retiming)."""
        head = self.map.signals[head_id]
        return head.state(t + self.signal_shift.get(head.intersection_id, 0.0))

    def control(self, connector: int) -> str:
        """``signal``, ``stop`` or ``none`` for the connector's intersection."""
        xid = self.map.lanes[connector].intersection_id
        return "none" if xid is None else self.map.intersections[xid].control

    def light(self, connector: int, t: float) -> str | None:
        """The connector's signal state at time ``t``, or ``None`` if it has no signal."""
        head = self.map.signal_of_connector.get(connector)
        return None if head is None else self.head_state(head, t)

    def must_stop_for_light(self, connector: int, t: float, dist: float, speed: float) -> bool:
        """Red, or yellow while the agent can still stop at 3.5 m/s^2 before the line."""
        state = self.light(connector, t)
        if state == "red":
            return True
        return state == "yellow" and dist > speed * speed / 7.0 + 1.0

    def begin_step(self) -> None:
        self.approach.clear()

    def note_approach(self, agent: Hashable, connector: int, eta: float) -> None:
        """Record that ``agent`` would enter ``connector`` in ``eta`` seconds (priority checks)."""
        self.approach[connector].append((agent, eta))

    def note_waiting(self, agent: Hashable, connector: int, since: float) -> None:
        """Record that ``agent`` is stopped at the stop line of ``connector`` since ``since``."""
        if self.commit_of.get(agent) != connector:
            self.waiting[connector].setdefault(agent, since)

    def request(
        self, agent: Hashable, connector: int, t: float, dist: float, speed: float, stopped: bool
    ) -> bool:
        """Whether ``agent`` may enter ``connector`` now; a yes commits it.

        Args:
            agent: a hashable agent key (``"ego"`` or a track id).
            connector: the lane connector id.
            t: simulation time, s.
            dist: distance from the agent's front to the stop line, m.
            speed: the agent's speed, m/s.
            stopped: whether the agent has completed a stop at the line (all-way stops).

        Returns:
            True if the agent may go (and is now committed).
        """
        if self.commit_of.get(agent) == connector:
            return True
        control = self.control(connector)
        if self.must_stop_for_light(connector, t, dist, speed):
            return False
        if control == "stop":
            if not stopped:
                return False
            mine = self.waiting[connector].get(agent, t)
            for c2 in self.conflicts[connector] | {connector}:
                for other, since in self.waiting[c2].items():
                    if other != agent and (since, str(other)) < (mine, str(agent)):
                        return False
        for c2 in self.conflicts[connector]:
            if self.occupants[c2] - {agent}:
                return False
        for c2 in self.yields_to[connector]:
            for other, eta in self.approach[c2]:
                if other != agent and eta < YIELD_HORIZON:
                    return False
        self.release(agent)
        self.commit_of[agent] = connector
        self.occupants[connector].add(agent)
        for queue in self.waiting.values():
            queue.pop(agent, None)
        return True

    def release(self, agent: Hashable) -> None:
        """Drop ``agent``'s commitment (it left the connector or the episode)."""
        c = self.commit_of.pop(agent, None)
        if c is not None:
            self.occupants[c].discard(agent)
        for queue in self.waiting.values():
            queue.pop(agent, None)

    def occupy(self, agent: Hashable, connector: int) -> None:
        """Mark an agent that is inside ``connector`` without having asked (an external ego)."""
        if self.commit_of.get(agent) != connector:
            self.release(agent)
            self.commit_of[agent] = connector
            self.occupants[connector].add(agent)
