"""Episode recording: one MCAP file of ROS 2 messages per simulated episode, and its collection.

- ``mcap_io``: ``EpisodeRecord``, ``write_episode(path, record)`` (temp name, then rename),
  ``read_episode(path)`` and ``read_metadata(path)`` (official ``mcap`` reader + ROS 2 decoder), and
  ``EpisodeError`` for malformed files (names the file, the topic and the time).
- ``collect``: ``feelwm collect``, the exploratory policy in B MJX worlds written as episode files, resumable.
"""

from feelwm_jax.data.mcap_io import (
    TOPICS,
    EpisodeError,
    EpisodeRecord,
    read_episode,
    read_metadata,
    write_episode,
)
from feelwm_jax.schema import PROPRIO_CHANNELS

__all__ = ["PROPRIO_CHANNELS", "TOPICS", "EpisodeError", "EpisodeRecord", "read_episode", "read_metadata",
           "write_episode"]
