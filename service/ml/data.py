"""Readings, validation, features, scalers, windows and the time split.

Units and signs (docs/architecture.md, DESIGN.md):

- A reading describes the 15-minute interval that ENDS at its timestamp:
  ``zone_temp_c`` is the zone air temperature at that instant; the other
  columns are the interval's means. Model step:
  ``T(t) = T(t - 15 min) + f(u(t), d(t), ...)`` with ``u(t)`` the reading at t.
- ``hvac_power_w``: thermal power delivered to the zone air, W,
  positive = heating, negative = cooling.
- Timestamps are timezone-aware; time-of-day features use the local clock of
  each timestamp's own UTC offset (the testbed writes a fixed offset).

Bad input raises :class:`DataError` naming the row (0-based data row) and/or
the column. Gaps in the 15-minute grid are NOT interpolated: the frame is
split into contiguous segments and no window ever spans a gap (documented
repair).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

COLUMNS: tuple[str, ...] = (
    "timestamp",
    "zone_temp_c",
    "outdoor_temp_c",
    "solar_w_m2",
    "occupancy",
    "hvac_power_w",
    "supply_airflow_m3s",
)
NUMERIC_COLUMNS: tuple[str, ...] = COLUMNS[1:]
STEP = timedelta(minutes=15)
STEP_HOURS = 0.25  # dt of one model step, h (TRV is reported in degC*h)

# Number of features per module; the order is fixed by the feature builders below.
# The modules' feature columns (outdoor temp, solar, sin, cos; occupancy, sin, cos): service.ml.layout.


class DataError(ValueError):
    """Invalid readings; ``row`` is the 0-based data row, ``column`` the offending column (either may be None)."""

    def __init__(self, message: str, *, row: int | None = None, column: str | None = None):
        super().__init__(message)
        self.row = row
        self.column = column


@dataclass
class ReadingsFrame:
    """Validated readings on the 15-minute grid, one numpy array per column.

    ``timestamps_utc`` is ``datetime64[s]`` in UTC; ``utc_offset_min`` the offset
    (minutes) each timestamp was written with, which gives the local clock.
    """

    timestamps_utc: np.ndarray  # (N,) datetime64[s], strictly increasing, multiples of 15 min
    utc_offset_min: np.ndarray  # (N,) int64, minutes east of UTC
    zone_temp_c: np.ndarray  # (N,) float64 degC
    outdoor_temp_c: np.ndarray  # (N,) float64 degC
    solar_w_m2: np.ndarray  # (N,) float64 W/m2
    occupancy: np.ndarray  # (N,) float64 0..1
    hvac_power_w: np.ndarray  # (N,) float64 W, + heating / - cooling
    supply_airflow_m3s: np.ndarray  # (N,) float64 m3/s

    def __len__(self) -> int:
        return int(self.zone_temp_c.shape[0])

    def slice(self, start: int, stop: int) -> ReadingsFrame:
        """Return rows [start, stop) as a new frame (views of the arrays)."""
        return ReadingsFrame(**{k: v[start:stop] for k, v in self.__dict__.items()})

    def local_hour(self) -> np.ndarray:
        """Return the local clock hour as a float in [0, 24) for each row."""
        local = self.timestamps_utc.astype("datetime64[s]").astype(np.int64) + self.utc_offset_min * 60
        return (local % 86400) / 3600.0

    def local_day(self) -> np.ndarray:
        """Return an integer day number of the local date of each row's interval (the one ending at it,
        so the 00:00 reading belongs to the day before)."""
        local = self.timestamps_utc.astype("datetime64[s]").astype(np.int64) + self.utc_offset_min * 60
        return (local - int(STEP.total_seconds())) // 86400

    def timestamp(self, i: int) -> datetime:
        """Return row ``i``'s timestamp as an aware datetime with its original offset."""
        secs = int(self.timestamps_utc[i].astype("datetime64[s]").astype(np.int64))
        tz = _fixed_tz(int(self.utc_offset_min[i]))
        return datetime.fromtimestamp(secs, tz=UTC).astimezone(tz)

    def iso(self, i: int) -> str:
        """Return row ``i``'s timestamp as ISO 8601 with its offset."""
        return self.timestamp(i).isoformat()

    def segments(self) -> list[tuple[int, int]]:
        """Return contiguous runs [start, stop) with exactly 15 minutes between rows."""
        if len(self) == 0:
            return []
        secs = self.timestamps_utc.astype("datetime64[s]").astype(np.int64)
        breaks = np.nonzero(np.diff(secs) != int(STEP.total_seconds()))[0] + 1
        bounds = [0, *breaks.tolist(), len(self)]
        return [(bounds[i], bounds[i + 1]) for i in range(len(bounds) - 1)]

    def records(self) -> list[dict]:
        """Return the rows as dicts with the CSV fields (timestamp as ISO string)."""
        return [
            {"timestamp": self.iso(i), **{c: float(getattr(self, c)[i]) for c in NUMERIC_COLUMNS}}
            for i in range(len(self))
        ]


def _fixed_tz(offset_min: int):
    from datetime import timezone

    return timezone(timedelta(minutes=offset_min))


def _parse_timestamp(value: object, row: int) -> datetime:
    if isinstance(value, datetime):
        ts = value
    elif isinstance(value, str):
        try:
            ts = datetime.fromisoformat(value.strip())
        except ValueError:
            raise DataError(f"row {row}: timestamp {value!r} is not ISO 8601", row=row, column="timestamp") from None
    else:
        raise DataError(f"row {row}: timestamp must be a string or datetime, got {type(value).__name__}",
                        row=row, column="timestamp")
    if ts.tzinfo is None or ts.utcoffset() is None:
        raise DataError(f"row {row}: timestamp {value!s} has no UTC offset (timestamps must be timezone-aware)",
                        row=row, column="timestamp")
    return ts


def _parse_number(value: object, row: int, column: str) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DataError(f"row {row}: column {column!r} value {value!r} is not a number", row=row, column=column) from None
    if not math.isfinite(x):
        raise DataError(f"row {row}: column {column!r} is {value!r} (NaN/inf not allowed)", row=row, column=column)
    return x


def frame_from_records(records: Iterable[Mapping[str, object]]) -> ReadingsFrame:
    """Validate readings (dicts with the CSV fields; timestamp aware datetime or ISO string) into a frame.

    Raises DataError for a missing field, a non-number, NaN/inf, a naive
    timestamp, a timestamp off the 15-minute grid, unsorted or duplicate
    timestamps, occupancy outside [0, 1], negative solar or airflow.
    """
    secs: list[int] = []
    offs: list[int] = []
    cols: dict[str, list[float]] = {c: [] for c in NUMERIC_COLUMNS}
    for row, rec in enumerate(records):
        for c in COLUMNS:
            if c not in rec:
                raise DataError(f"row {row}: missing field {c!r}", row=row, column=c)
        ts = _parse_timestamp(rec["timestamp"], row)
        off = ts.utcoffset()
        assert off is not None
        epoch = ts.timestamp()
        if epoch % STEP.total_seconds() != 0:
            raise DataError(f"row {row}: timestamp {ts.isoformat()} is not on the 15-minute grid",
                            row=row, column="timestamp")
        if secs and epoch <= secs[-1]:
            kind = "duplicate" if epoch == secs[-1] else "unsorted (earlier than the previous row)"
            raise DataError(f"row {row}: timestamp {ts.isoformat()} is {kind}", row=row, column="timestamp")
        secs.append(int(epoch))
        offs.append(int(off.total_seconds() // 60))
        for c in NUMERIC_COLUMNS:
            cols[c].append(_parse_number(rec[c], row, c))
        occ = cols["occupancy"][-1]
        if not -1e-9 <= occ <= 1 + 1e-9:
            raise DataError(f"row {row}: occupancy {occ} outside [0, 1] (fraction of design occupancy)",
                            row=row, column="occupancy")
        for c in ("solar_w_m2", "supply_airflow_m3s"):
            if cols[c][-1] < -1e-9:
                raise DataError(f"row {row}: column {c!r} is negative ({cols[c][-1]})", row=row, column=c)
    if not secs:
        raise DataError("no readings")
    return ReadingsFrame(
        timestamps_utc=np.array(secs, dtype="datetime64[s]"),
        utc_offset_min=np.array(offs, dtype=np.int64),
        **{c: np.asarray(v, dtype=np.float64) for c, v in cols.items()},
    )


def load_readings_csv(path: str | Path) -> ReadingsFrame:
    """Read a readings CSV with exactly the columns of COLUMNS (any order) into a validated frame.

    ``row`` in a DataError is the 0-based data row (file line = row + 2).
    """
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames or []
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise DataError(f"{path}: missing column(s) {', '.join(missing)}; expected {','.join(COLUMNS)}",
                            column=missing[0])
        extra = [c for c in header if c not in COLUMNS]
        if extra:
            raise DataError(f"{path}: unexpected column(s) {', '.join(extra)}; expected exactly {','.join(COLUMNS)}",
                            column=extra[0])
        rows = list(reader)
    for row, rec in enumerate(rows):
        if None in rec or any(v is None for v in rec.values()):
            raise DataError(f"row {row} (line {row + 2}): wrong number of fields", row=row)
    try:
        return frame_from_records(rows)
    except DataError as err:
        if err.row is not None:
            raise DataError(f"{path} line {err.row + 2}: {err}", row=err.row, column=err.column) from None
        raise


# --------------------------------------------------------------------------- scalers and features


@dataclass
class Scalers:
    """Physically anchored scalers, serialisable as a dict.

    Temperatures: (T - temp_center_c) / temp_scale_c (positive affine, so the
    sign of dT/du is kept). Solar: / solar_scale_w_m2. HVAC power: ONLY a
    positive constant, u / u_scale_w, so 0 W stays exactly 0 (DESIGN.md: the
    authors' min-max scaling of u adds a spurious heat offset).
    """

    temp_center_c: float = 20.0  # degC mapped to 0
    temp_scale_c: float = 10.0  # degC per scaled unit
    solar_scale_w_m2: float = 1000.0  # W/m2 per scaled unit
    u_scale_w: float = 2000.0  # W per scaled unit (fixed positive constant; 0 W -> 0)
    max_cooling_w: float = 2000.0  # |u| of "maximum cooling" in TRV and the policy's bound, W

    def __post_init__(self) -> None:
        for name in ("temp_scale_c", "solar_scale_w_m2", "u_scale_w", "max_cooling_w"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Scalers.{name} must be finite and > 0, got {v}")

    def t(self, temp_c):
        return (temp_c - self.temp_center_c) / self.temp_scale_c

    def t_inv(self, temp_s):
        return temp_s * self.temp_scale_c + self.temp_center_c

    def u(self, power_w):
        return power_w / self.u_scale_w

    def u_inv(self, u_s):
        return u_s * self.u_scale_w

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, float]) -> Scalers:
        return cls(**{k: float(v) for k, v in d.items()})

    @classmethod
    def fit(cls, frame: ReadingsFrame, rows: np.ndarray | slice | None = None,
            max_cooling_w: float | None = None) -> Scalers:
        """Derive the u constant (and max cooling) from the training rows: the largest |u| seen."""
        u = frame.hvac_power_w if rows is None else frame.hvac_power_w[rows]
        umax = float(np.max(np.abs(u))) if u.size else 0.0
        cool = float(-np.min(u)) if u.size else 0.0
        scale = umax if umax > 1.0 else 1000.0  # a frame without HVAC activity still needs a positive constant
        mc = max_cooling_w if max_cooling_w is not None else (cool if cool > 1.0 else scale)
        return cls(u_scale_w=scale, max_cooling_w=mc)


@dataclass
class Features:
    """Per-step scaled features of a frame (float64); windows are index views into these."""

    ext: np.ndarray  # (N, N_EXT) outdoor temp scaled, solar scaled, sin h, cos h
    int_: np.ndarray  # (N, N_INT) occupancy, sin h, cos h
    temp: np.ndarray  # (N,) zone temp scaled
    u: np.ndarray  # (N,) hvac power scaled (0 W -> 0)


def time_features(local_hour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (sin, cos) of the local hour of day."""
    ang = 2.0 * np.pi * local_hour / 24.0
    return np.sin(ang), np.cos(ang)


def build_features(frame: ReadingsFrame, sc: Scalers) -> Features:
    """Scale a frame's columns into module inputs, in the order of layout.EXT_FEATURES and INT_FEATURES."""
    s, c = time_features(frame.local_hour())
    ext = np.stack([sc.t(frame.outdoor_temp_c), frame.solar_w_m2 / sc.solar_scale_w_m2, s, c], axis=1)
    int_ = np.stack([frame.occupancy, s, c], axis=1)
    return Features(ext=ext, int_=int_, temp=sc.t(frame.zone_temp_c), u=sc.u(frame.hvac_power_w))


# --------------------------------------------------------------------------- windows and split


@dataclass
class Windows:
    """A batch of model windows (float64 numpy). The decision point is the last history row.

    History rows are measured inputs (t0-H+1 .. t0); the horizon is t0+1 .. t0+F.
    """

    hist_ext: np.ndarray  # (B, H, N_EXT)
    hist_int: np.ndarray  # (B, H, N_INT)
    hist_temp: np.ndarray  # (B, H) scaled zone temp, last entry = measured T at t0
    hist_u: np.ndarray  # (B, H) scaled u
    fut_ext: np.ndarray  # (B, F, N_EXT)
    fut_int: np.ndarray  # (B, F, N_INT)
    fut_u: np.ndarray  # (B, F) scaled u (measured, or a what-if sequence)
    target: np.ndarray  # (B, F) scaled measured zone temp (NaN when unknown)
    decision_index: np.ndarray  # (B,) row index of t0 in the frame

    def __len__(self) -> int:
        return int(self.hist_temp.shape[0])

    def take(self, idx) -> Windows:
        return Windows(**{k: v[idx] for k, v in self.__dict__.items()})

    def with_u(self, fut_u: np.ndarray) -> Windows:
        """Return the same windows with another future u (scaled)."""
        w = Windows(**self.__dict__)
        w.fut_u = np.broadcast_to(fut_u, self.fut_u.shape).astype(np.float64)
        return w


def window_starts(frame: ReadingsFrame, history: int, horizon: int, lo: int = 0, hi: int | None = None,
                  stride: int = 1) -> np.ndarray:
    """Return decision-point rows t0 whose history and horizon lie in one contiguous segment, horizon in [lo, hi).

    The history may reach back before ``lo`` (it is measured input, not a target).
    """
    hi = len(frame) if hi is None else hi
    out: list[np.ndarray] = []
    for a, b in frame.segments():
        first = max(a + history - 1, lo - 1)  # t0 >= a+H-1 and horizon starts at t0+1 >= lo
        last = min(b, hi) - horizon - 1  # t0 + horizon <= min(b, hi) - 1
        if last >= first:
            out.append(np.arange(first, last + 1, stride))
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def make_windows(feat: Features, t0: np.ndarray, history: int, horizon: int) -> Windows:
    """Gather windows at decision rows ``t0`` (row indices) from per-step features."""
    t0 = np.asarray(t0, dtype=np.int64)
    hi = t0[:, None] + np.arange(-history + 1, 1)[None, :]  # (B, H)
    fi = t0[:, None] + np.arange(1, horizon + 1)[None, :]  # (B, F)
    return Windows(
        hist_ext=feat.ext[hi], hist_int=feat.int_[hi], hist_temp=feat.temp[hi], hist_u=feat.u[hi],
        fut_ext=feat.ext[fi], fut_int=feat.int_[fi], fut_u=feat.u[fi], target=feat.temp[fi], decision_index=t0,
    )


@dataclass
class Split:
    """Row boundaries of a time split: train [0, val_start), validation [val_start, test_start), test [test_start, N)."""

    val_start: int
    test_start: int
    n: int

    def to_dict(self) -> dict:
        return asdict(self)


def time_split(frame: ReadingsFrame, test_fraction: float = 0.2, val_fraction: float = 0.15) -> Split:
    """Split by local calendar day: the last ``test_fraction`` of the days is test, the last
    ``val_fraction`` of the remaining days validation, the rest training (never random windows)."""
    if not (0 < test_fraction < 1 and 0 < val_fraction < 1):
        raise ValueError("test_fraction and val_fraction must be in (0, 1)")
    days = frame.local_day()
    uniq = np.unique(days)
    n_days = len(uniq)
    n_test = max(1, math.ceil(round(n_days * test_fraction, 9)))
    n_val = max(1, math.ceil(round((n_days - n_test) * val_fraction, 9)))
    if n_days - n_test - n_val < 1:
        raise DataError(f"{n_days} day(s) of readings are too few for a train/validation/test split "
                        f"(need at least 3 days)")
    test_day0 = uniq[n_days - n_test]
    val_day0 = uniq[n_days - n_test - n_val]
    test_start = int(np.searchsorted(days, test_day0, side="left"))
    val_start = int(np.searchsorted(days, val_day0, side="left"))
    return Split(val_start=val_start, test_start=test_start, n=len(frame))
