"""Stored readings -> the model's ReadingsFrame, on the building's local clock.

The models' time-of-day features come from each row's UTC offset, so training
and serving must build frames the same way: timestamps in the building's time
zone (a DST zone gives each row its own offset). Stored rows are already
validated, so the frame is built directly from arrays (the CSV path,
``frame_from_records``, re-validates row by row and is slower).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from zoneinfo import ZoneInfo

import numpy as np

from service.control.forecast import utc_offsets_s
from service.ml.data import NUMERIC_COLUMNS, ReadingsFrame
from service.storage.models import Reading


def frame_for_building(rows: Sequence[Reading], tz: ZoneInfo) -> ReadingsFrame:
    """Build a frame from stored readings (ordered by time) with local UTC offsets of ``tz``."""
    if not rows:
        raise ValueError("no readings")
    secs = np.fromiter((r.ts.timestamp() for r in rows), dtype=np.float64, count=len(rows)).astype(np.int64)
    cols = {c: np.fromiter((getattr(r, c) for r in rows), dtype=np.float64, count=len(rows)) for c in NUMERIC_COLUMNS}
    return frame_from_columns(secs, tz, cols)


def frame_from_columns(secs: np.ndarray, tz: ZoneInfo, columns: Mapping[str, np.ndarray]) -> ReadingsFrame:
    """The frame of :func:`frame_for_building` from columns: ``secs`` the interval-end epoch seconds
    (ascending), ``columns`` every one of NUMERIC_COLUMNS; offsets by :func:`utc_offsets_s`."""
    secs = np.asarray(secs, dtype=np.int64)
    offsets_min = utc_offsets_s(secs, tz) // 60
    return ReadingsFrame(
        timestamps_utc=secs.astype("datetime64[s]"),
        utc_offset_min=offsets_min,
        **{c: np.asarray(columns[c], dtype=np.float64) for c in NUMERIC_COLUMNS},
    )
