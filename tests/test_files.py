"""bevad.files: the shared lock and the atomic JSON write."""

import fcntl
import json

from bevad.files import file_lock, write_json


def test_write_json_replaces_the_file_whole_and_leaves_no_temp(tmp_path):
    path = tmp_path / "a.json"
    write_json(path, {"x": 1})
    write_json(path, {"x": 2.5, "y": [1, 2]})
    assert json.loads(path.read_text()) == {"x": 2.5, "y": [1, 2]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_file_lock_excludes_another_holder_until_released(tmp_path):
    path = tmp_path / "sub" / ".lock"  # the parent directory is created
    with file_lock(path):
        with open(path) as other:  # another open file description, as another process has
            try:
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
                got = True
            except BlockingIOError:
                got = False
        assert not got
    with open(path) as other:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free again
