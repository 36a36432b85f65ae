"""docs/recipes.md covers every shipped config and names no config that does not exist."""

import re
from pathlib import Path

from recipes.config import list_configs

DOC = Path(__file__).resolve().parents[2] / "docs" / "recipes.md"


def test_every_shipped_config_is_documented():
    text = DOC.read_text()
    names = [name for name, _ in list_configs()]
    # The ten scaling configs appear through their loop (`scaling_diffusion_k`); the rest by name.
    missing = [
        n
        for n in names
        if f"`{n}`" not in text and not re.fullmatch(r"scaling_(diffusion|point)_[0-4]", n)
    ]
    assert "`scaling_diffusion_k` and `scaling_point_k`, k = 0..4" in text
    assert not missing, f"not in docs/recipes.md: {missing}"


def test_commands_name_only_shipped_configs():
    names = {name for name, _ in list_configs()}
    used = set(re.findall(r"bevad train ([a-z][a-z0-9_]+)(?![\w$])", DOC.read_text()))
    assert used, "no bevad train commands found"
    assert used <= names, f"docs/recipes.md runs unknown configs: {sorted(used - names)}"
