"""kill -9 a real process while it saves the database, many times: old or new must always load, never a mix."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from spherevlad_ros.core.database import DescriptorDatabase

REPO = Path(__file__).resolve().parent.parent

# The child saves two databases of different size and content alternately to the same path, forever.
CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from spherevlad_ros.core.database import DatabaseEntry, DescriptorDatabase

    path = sys.argv[1]
    dbs = []
    for n, value in ((300, 1.0), (500, 2.0)):
        db = DescriptorDatabase(256, "identity", {"backend": "test"})
        db.add_batch(np.full((n, 256), value, np.float32), [DatabaseEntry(stamp=float(i)) for i in range(n)])
        dbs.append(db)
    dbs[0].save(path)
    print("ready", flush=True)
    i = 0
    while True:
        dbs[i % 2].save(path)
        i += 1
    """
)


def test_kill_9_during_save_leaves_old_or_new(tmp_path):
    path = tmp_path / "db"
    rng = random.Random(0)
    seen = {300: 0, 500: 0}
    kills = mid_save = 0
    # kill until 8 kills have landed in the middle of a save (how many it takes depends on the machine's load)
    while mid_save < 8 and kills < 80:
        kills += 1
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(path)],
            stdout=subprocess.PIPE,
            text=True,
            env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
        )
        try:
            assert child.stdout is not None
            assert child.stdout.readline().strip() == "ready"
            time.sleep(rng.uniform(0.0, 0.15))
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait(30)
        mid_save += any(p.name.startswith(".db.tmp-") for p in tmp_path.iterdir())
        db = DescriptorDatabase.load(path, expected_identity="identity", expected_dim=256)
        assert len(db) in seen, len(db)
        value = 1.0 if len(db) == 300 else 2.0
        assert np.all(db.descriptors == value)  # never one save's entries with the other's descriptors
        assert db.next_id == len(db)
        seen[len(db)] += 1
    assert sum(seen.values()) == kills
    assert mid_save >= 8, f"only {mid_save} of {kills} kills landed during a save"
    # Interrupted saves leave half-written temporaries; the next save removes those of dead processes.
    DescriptorDatabase.load(path).save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["db"]
