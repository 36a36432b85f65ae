"""PDMS / EPDMS sub-metrics, each a vectorised function over proposals (``pdms.md`` 1, 2).

Modules: :mod:`.boxes` (ego corners, exact box overlap), :mod:`.areas` (ego map flags, DAC,
DDC), :mod:`.collisions` (NC, TTC), :mod:`.progress` (EP), :mod:`.comfort` (C, HC, EC),
:mod:`.traffic` (TLC, LK).
"""

from navsim_adapter.metrics.areas import EgoAreas, dac, ddc, ego_areas
from navsim_adapter.metrics.boxes import boxes_intersect, ego_corners
from navsim_adapter.metrics.collisions import no_at_fault_collision, time_to_collision
from navsim_adapter.metrics.comfort import comfort_checks, extended_comfort
from navsim_adapter.metrics.progress import (
    normalize_progress_v1,
    normalize_progress_v2,
    raw_progress,
)
from navsim_adapter.metrics.traffic import lane_keeping, traffic_light_compliance

__all__ = [
    "EgoAreas",
    "boxes_intersect",
    "comfort_checks",
    "dac",
    "ddc",
    "ego_areas",
    "ego_corners",
    "extended_comfort",
    "lane_keeping",
    "no_at_fault_collision",
    "normalize_progress_v1",
    "normalize_progress_v2",
    "raw_progress",
    "time_to_collision",
    "traffic_light_compliance",
]
