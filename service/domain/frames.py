"""Stored readings -> the model's ReadingsFrame, on the building's local clock.

The models' time-of-day features come from each row's UTC offset, so training
and serving must build frames the same way: timestamps in the building's time
zone (a DST zone gives each row its own offset). Stored rows are already
validated, so the frame is built directly from arrays (the CSV path,
``frame_from_records``, re-validates row by row and is slower).
"""

from __future__ import annotations

from collections.abc import Sequence
from zoneinfo import ZoneInfo

import numpy as np

from service.ml.data import NUMERIC_COLUMNS, ReadingsFrame
from service.storage.models import Reading


def frame_for_building(rows: Sequence[Reading], tz: ZoneInfo) -> ReadingsFrame:
    """Build a frame from stored readings (ordered by time) with local UTC offsets of ``tz``."""
    if not rows:
        raise ValueError("no readings")
    secs = np.fromiter((int(r.ts.timestamp()) for r in rows), dtype=np.int64, count=len(rows))
    offsets = np.fromiter(
        (int(r.ts.astimezone(tz).utcoffset().total_seconds() // 60) for r in rows),  # type: ignore[union-attr]
        dtype=np.int64,
        count=len(rows),
    )
    cols = {c: np.fromiter((getattr(r, c) for r in rows), dtype=np.float64, count=len(rows)) for c in NUMERIC_COLUMNS}
    return ReadingsFrame(timestamps_utc=secs.astype("datetime64[s]"), utc_offset_min=offsets, **cols)
