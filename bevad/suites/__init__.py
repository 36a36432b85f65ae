"""Fixed, versioned test sets of the built-in world (DESIGN.md "Benchmarks on the built-in world").

* ``worldtest`` (open loop, :mod:`bevad.suites.worldtest`): episodes on the held-out map, every
  scenario with several seeds, scenes every 0.5 s, curated like NAVSIM's ``navtest`` (trivial
  scenes and scenes the expert's own log fails are dropped). The episode list and the curated
  token list ship with the package (``bevad/suites/data/worldtest-v2.json``), like NAVSIM's scene
  filter files: ``bevad collect --split worldtest`` writes the logs, ``bevad score --split
  worldtest`` scores exactly the listed tokens.
* ``worldbench`` (closed loop, :mod:`bevad.suites.worldbench`): full-length routes on the held-out
  map, several per scenario, never cut by a tick cap: ``bevad drive --routes worldbench``.

Both files are rebuilt by ``python -m bevad.suites.build`` after the world changes (a new
version then gets a new file name; see ``docs/world.md``).
"""

from __future__ import annotations

from bevad.suites.files import SuiteError, load_suite, suite_names, suite_path

__all__ = ["SuiteError", "load_suite", "suite_names", "suite_path"]
