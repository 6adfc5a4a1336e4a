"""Any flight log: an MCAP file (`recon.mcap_reader`) or a ROS bag (`recon.rosbag_reader`), behind one
`read_index` and one `open_log`, both giving mcap_reader's index and normalised records."""

from __future__ import annotations

from pathlib import Path

from recon import mcap_reader as mr
from recon import rosbag_reader as rb


def read_index(path: str | Path) -> mr.LogIndex:
    path = Path(path)
    return rb.read_index(path) if rb.is_bag(path) else mr.read_index(path)


def open_log(path: str | Path) -> mr.McapLog | rb.BagLog:
    path = Path(path)
    return rb.BagLog(path) if rb.is_bag(path) else mr.McapLog(path)
