"""Loaders for real data: generic CSV/Parquet tables, the wall-following sonar log, aeon ``.ts``
classification files, ROS bags / MCAP (optional ``rosbags`` package), and ``table_corpus`` /
``rosbag_corpus``: train/test corpora of one's own files, the targets of ``conf/corpus/table.yaml``
and ``conf/corpus/rosbag.yaml``.

One module per format: ``table`` (CSV / Parquet), ``wall_following``, ``ts`` (aeon), ``rosbag``;
``own_corpus`` holds what the corpora of one's own files share (paths, segment files, splits)."""

from hmm2torch.corpora.loaders.own_corpus import SPLIT_NAMES, cut_run_in_time, expand_paths
from hmm2torch.corpora.loaders.rosbag import load_rosbag, rosbag_corpus
from hmm2torch.corpora.loaders.table import load_table, table_corpus
from hmm2torch.corpora.loaders.ts import load_ts, read_ts
from hmm2torch.corpora.loaders.wall_following import DEFAULT_WALL_FOLLOWING, load_wall_following

__all__ = [
    "DEFAULT_WALL_FOLLOWING",
    "SPLIT_NAMES",
    "cut_run_in_time",
    "expand_paths",
    "load_rosbag",
    "load_table",
    "load_ts",
    "load_wall_following",
    "read_ts",
    "rosbag_corpus",
    "table_corpus",
]
