"""Readings validation, scalers, windows and the time split."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from service.ml.data import (
    COLUMNS,
    DataError,
    Scalers,
    build_features,
    frame_from_records,
    load_readings_csv,
    make_windows,
    time_split,
    window_starts,
)
from tests.ml.rc_fake import simulate, write_csv

TZ = timezone(timedelta(hours=-7))


def records(n=8, start=datetime(2017, 6, 1, 0, 15, tzinfo=TZ)):
    return [
        {"timestamp": (start + timedelta(minutes=15 * i)).isoformat(), "zone_temp_c": 24.0 + 0.1 * i,
         "outdoor_temp_c": 20.0, "solar_w_m2": 0.0, "occupancy": 1.0, "hvac_power_w": -1000.0 * (i % 2),
         "supply_airflow_m3s": 0.08 * (i % 2)}
        for i in range(n)
    ]


def write(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(str(r[c]) for c in header) for r in rows) + "\n")


def test_csv_roundtrip(tmp_path):
    fr = simulate(days=2, seed=0)
    write_csv(fr, tmp_path / "r.csv")
    back = load_readings_csv(tmp_path / "r.csv")
    assert len(back) == len(fr)
    np.testing.assert_allclose(back.zone_temp_c, fr.zone_temp_c)
    assert back.iso(0) == "2017-06-01T00:15:00-07:00"
    assert back.local_hour()[0] == pytest.approx(0.25)  # local clock of the -07:00 offset


def test_missing_column_named(tmp_path):
    header = [c for c in COLUMNS if c != "occupancy"]
    write(tmp_path / "r.csv", header, records())
    with pytest.raises(DataError, match="occupancy") as e:
        load_readings_csv(tmp_path / "r.csv")
    assert e.value.column == "occupancy"


def test_extra_column_rejected(tmp_path):
    rows = [dict(r, co2=400) for r in records()]
    write(tmp_path / "r.csv", [*COLUMNS, "co2"], rows)
    with pytest.raises(DataError, match="co2"):
        load_readings_csv(tmp_path / "r.csv")


def test_nan_names_row_and_column(tmp_path):
    rows = records()
    rows[5]["outdoor_temp_c"] = "nan"
    write(tmp_path / "r.csv", COLUMNS, rows)
    with pytest.raises(DataError, match="line 7") as e:
        load_readings_csv(tmp_path / "r.csv")
    assert (e.value.row, e.value.column) == (5, "outdoor_temp_c")


@pytest.mark.parametrize("mutate, match", [
    (lambda rs: rs.insert(4, dict(rs[3])), "duplicate"),
    (lambda rs: rs.__setitem__(4, dict(rs[4], timestamp=rs[1]["timestamp"])), "unsorted"),
    (lambda rs: rs.__setitem__(2, dict(rs[2], timestamp="2017-06-01T00:45:00")), "UTC offset"),
    (lambda rs: rs.__setitem__(2, dict(rs[2], timestamp="2017-06-01T00:44:00-07:00")), "15-minute grid"),
    (lambda rs: rs.__setitem__(2, dict(rs[2], occupancy=3)), "occupancy"),
    (lambda rs: rs.__setitem__(2, dict(rs[2], zone_temp_c="warm")), "not a number"),
])
def test_bad_rows(mutate, match):
    rs = records()
    mutate(rs)
    with pytest.raises(DataError, match=match) as e:
        frame_from_records(rs)
    assert e.value.row is not None


def test_records_accept_datetimes():
    rs = records()
    rs[0]["timestamp"] = datetime(2017, 6, 1, 0, 15, tzinfo=TZ)
    fr = frame_from_records(rs)
    assert fr.iso(0) == "2017-06-01T00:15:00-07:00"


def test_gap_windows_never_span_it():
    fr = simulate(days=4, seed=0)
    keep = np.ones(len(fr), bool)
    keep[150:160] = False  # a 2.5 h gap: no interpolation, windows split around it
    fr = fr.slice(0, len(fr))
    fr = type(fr)(**{k: v[keep] for k, v in fr.__dict__.items()})
    assert len(fr.segments()) == 2
    t0 = window_starts(fr, 8, 12)
    seg_b = fr.segments()[0][1]
    for t in t0:
        assert not (t - 7 < seg_b <= t + 12), "a window spans the gap"
    assert (t0 < seg_b).any() and (t0 >= seg_b).any()


def test_u_scaler_keeps_zero():
    fr = simulate(days=2, seed=0)
    sc = Scalers.fit(fr)
    feat = build_features(fr, sc)
    off = fr.hvac_power_w == 0
    assert off.any() and np.all(feat.u[off] == 0.0)
    assert sc.u_scale_w == pytest.approx(np.abs(fr.hvac_power_w).max())
    assert sc.u(0.0) == 0.0 and sc.u_inv(sc.u(-1234.5)) == pytest.approx(-1234.5)
    assert Scalers.from_dict(sc.to_dict()) == sc


def test_time_split_by_days():
    fr = simulate(days=20, seed=0)
    sp = time_split(fr, test_fraction=0.2, val_fraction=0.15)
    days = fr.local_day()
    assert len(np.unique(days[sp.test_start:])) == 4  # last 20 % of 20 days
    assert len(np.unique(days[sp.val_start:sp.test_start])) == 3  # ceil(15 % of 16)
    assert days[sp.val_start - 1] < days[sp.val_start] and days[sp.test_start - 1] < days[sp.test_start]
    # Horizons stay inside their split (history may look back: it is measured input).
    tr = window_starts(fr, 48, 96, 0, sp.val_start)
    assert tr.max() + 96 < sp.val_start
    w = make_windows(build_features(fr, Scalers.fit(fr)), tr[:3], 48, 96)
    assert w.hist_temp.shape == (3, 48) and w.fut_u.shape == (3, 96) and w.fut_ext.shape == (3, 96, 4)


def test_too_few_days():
    with pytest.raises(DataError, match="too few"):
        time_split(simulate(days=2, seed=0))
