"""The HTML leaderboard: content, escaping, and (when Chromium is installed) its layout at 1200 px
in a real headless browser: no horizontal scrolling."""

import re
import shutil
import subprocess

import pytest

from navsim_adapter.leaderboard import Leaderboard

V1 = {
    "score": 0.8123,
    "no_at_fault_collisions": 0.95,
    "drivable_area_compliance": 0.9,
    "driving_direction_compliance": 0.99,
    "time_to_collision_within_bound": 0.93,
    "ego_progress": 0.75,
    "comfort": 1.0,
}


def _board(tmp_path, version="v1.1"):
    db = Leaderboard(tmp_path / "lb.sqlite")
    metrics = V1 if version == "v1.1" else {
        **V1, "traffic_light_compliance": 1.0, "lane_keeping": 0.9, "history_comfort": 1.0,
        "extended_comfort": float("nan"),
    }  # fmt: skip
    if version == "v2":
        metrics.pop("comfort")
    for i, name in enumerate(["cv", "bevad_m", "a-planner-with-a-really-long-name-" * 3, "<b>"]):
        db.add(name, version, "worldtest", {**metrics, "score": 0.2 * i + 0.1}, num_scenes=120,
               scene_set="abc")  # fmt: skip
    db.add("lucky", version, "worldtest", metrics, num_scenes=1, scene_set="def")
    return db


def test_page_puts_the_score_first_with_short_names_tooltips_and_bars(tmp_path):
    page = _board(tmp_path).to_html("v1.1")
    heads = re.findall(r"<th[^>]*>([^<]*)</th>", page)
    assert heads[:12] == ["#", "name", "PDMS", "NC", "DAC", "DDC", "TTC", "EP", "C", "split",
                          "scenes", "date"]  # fmt: skip
    assert '<th title="no at-fault collisions (%)">NC</th>' in page
    assert '<th title="ego progress (%)">EP</th>' in page
    assert page.count("<table") == 2  # 120 scenes and 1 scene are never ranked together
    assert "worldtest &middot; 120 scenes" in page and "1 scene &middot;" in page
    assert '<span style="width:81.2%">' in page  # the bar of a score of 81.23 %
    assert "&lt;b&gt;" in page and "<b>" not in page.split("<body>")[1]
    assert "addEventListener" in page  # sortable
    first = page.index('class="name" data-v="')
    assert page[first:].startswith('class="name" data-v="&lt;b&gt;"')  # best first (0.7)


def test_v2_page_marks_undefined_sub_scores(tmp_path):
    page = _board(tmp_path, "v2").to_html("v2")
    assert ">EPDMS</th>" in page and ">TLC</th>" in page and ">EC</th>" in page
    assert 'title="not defined on these scenes">n/a</td>' in page


_CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_CHROMIUM is None, reason="needs chromium (apt-get install chromium)")
@pytest.mark.parametrize("version", ["v1.1", "v2"])
def test_page_fits_1200_px_without_horizontal_scrolling_in_chromium(tmp_path, version):
    page = _board(tmp_path, version).to_html(version)
    probe = (
        "<script>document.body.setAttribute('data-overflow', String("
        "document.documentElement.scrollWidth - document.documentElement.clientWidth));"
        "</script></body>"
    )
    path = tmp_path / "board.html"
    path.write_text(page.replace("</body>", probe))
    cmd = [_CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--no-first-run", "--window-size=1200,900", "--dump-dom", path.as_uri()]  # fmt: skip
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    overflow = re.search(r'data-overflow="(-?\d+)"', dom)
    assert overflow is not None, dom[:500]
    assert int(overflow.group(1)) <= 0
