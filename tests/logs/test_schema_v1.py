"""The reader still reads schema-version-1 logs (written before logs v2, issue #15).

``fixtures/schema_v1_episode.mcap`` was written by bevad at commit 5008da7 (schema version 1)::

    info, frames = synthetic_episode(num_frames=3, width=32, height=16, seed=0)
    write_episode(path, info, frames, {"lanes": [{"id": 11, "centerline": [[0.0, -1.75], [80.0, -1.75]]}]})

Version-1 intrinsics used the pixel-corner convention (``cx = W / 2``); the reader returns them in
the OpenCV pixel-centre convention of version 2 (``cx = W / 2 - 0.5``), which describes the same
images.
"""

from pathlib import Path

import numpy as np

from bevad.logs.reader import LogReader
from bevad.world.testing import synthetic_episode

FIXTURE = Path(__file__).parent / "fixtures" / "schema_v1_episode.mcap"


def test_schema_v1_log_reads_with_todays_reader():
    reader = LogReader(FIXTURE)
    info, frames = synthetic_episode(num_frames=3, width=32, height=16, seed=0)
    assert reader.schema_version == 1 and reader.complete and reader.num_frames == 3
    assert reader.lost_frames == []
    assert reader.info.scenario == info.scenario and reader.info.seed == 0
    assert reader.map_dict == {"lanes": [{"id": 11, "centerline": [[0.0, -1.75], [80.0, -1.75]]}]}
    got = list(reader.frames())
    assert [f.index for f in got] == [0, 1, 2]
    for a, b in zip(got, frames, strict=True):
        assert a.timestamp_ns == b.timestamp_ns
        np.testing.assert_array_equal(a.ego.pose, b.ego.pose)
        assert [o.track_id for o in a.objects] == [o.track_id for o in b.objects]
        np.testing.assert_array_equal(a.objects[0].center, b.objects[0].center)
        assert [t.state for t in a.traffic_lights] == [t.state for t in b.traffic_lights]
        # JPEG at quality 90: close to the rendered pixels, not equal
        diff = np.abs(a.images.astype(int) - b.images.astype(int)).mean()
        assert diff < 6.0
    for cam, ref in zip(reader.cameras, info.cameras, strict=True):
        np.testing.assert_allclose(cam.cam2ego, ref.cam2ego, atol=1e-12)
        assert cam.intrinsics[0, 0] == ref.intrinsics[0, 0]
        # v1 stored cx = W / 2 (pixel corners); read back as OpenCV pixel centres
        assert cam.intrinsics[0, 2] == 32 / 2 - 0.5 and cam.intrinsics[1, 2] == 16 / 2 - 0.5
