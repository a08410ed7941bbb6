"""What a stair-bench demo file is: its schema tag, the attributes and arrays each demo must
have, and the error for files that are not that. The writer (`store.py`) and the reader
(`reader.py`) both import it, so neither needs the other to know the format.
"""

from __future__ import annotations

from stair_bench.errors import StairBenchError

SCHEMA = "stair-bench-demos/1"
FILE_ATTRS = ("task", "style", "config", "attempts", "failed_seeds", "next_index")
DEMO_ATTRS = ("task", "style", "seed", "success", "num_samples")
FRAME_KEYS = ("actions", "phase", "key_conditions", "key_moment", "pose_error", "states", "obs/qpos")


class DatasetError(StairBenchError):
    """A demonstration file that is damaged, foreign, of another schema, or inconsistent."""
