"""IMU bytes corrupted (1e-3 per byte) and dropped: every damaged packet is refused, no intact
packet is lost, no sample is invented, and the session stores the counts.

The IMU simulator logs, for every packet it sent, how many of its bytes it altered or dropped;
the session's samples are walked along that log by their time counter. Virtual time: the bytes
damaged are the same on every run.
"""
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "validation"))
from campaign import corruption as fc  # noqa: E402

pytestmark = pytest.mark.timeout(300)


@pytest.mark.parametrize("corrupt, drop", [(1e-3, 0.0), (1e-3, 2e-4), (0.0, 1e-3)])
def test_damaged_packets_detected_and_intact_ones_kept(tmp_path, corrupt, drop):
    r = fc.corruption_run(tmp_path, corrupt=corrupt, drop=drop, seed=int(1e6 * (corrupt + 3 * drop)))
    assert r["rc"] == 0 and r["status"] == "completed" and not r["traceback"], r
    # at these rates ~1.8 % of 18-byte packets are hit: enough to mean something
    assert r["packets_damaged"] >= 20, r
    assert r["damaged_accepted"] == 0, r
    assert r["samples_invented"] == 0, r
    assert r["intact_lost"] == 0, r
    q = r["quality"]
    assert q["good_packets"] == r["samples_in_session"] == r["packets_intact"], r
    # every damaged packet shows in the counters: a checksum failure or skipped bytes
    assert 0 < q["bad_packets"] <= r["packets_damaged"], r
    assert q["skipped_bytes"] >= q["bad_packets"], r


def test_match_packets_notices_each_kind_of_mistake():
    """The comparison itself must be able to fail."""
    import numpy as np

    sent = np.arange(0, 5600, 56, dtype=np.uint16)
    damaged = np.zeros(len(sent), bool)
    damaged[[10, 40]] = True
    good = sent[~damaged]
    assert fc.match_packets(good, sent, damaged) == {"damaged_accepted": 0, "samples_invented": 0,
                                                     "intact_lost": 0}
    assert fc.match_packets(sent, sent, damaged)["damaged_accepted"] == 2
    assert fc.match_packets(np.delete(good, 5), sent, damaged)["intact_lost"] == 1
    assert fc.match_packets(np.insert(good, 7, 3), sent, damaged)["samples_invented"] == 1
