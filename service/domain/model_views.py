"""Dashboard views of a model version, rebuilt from its artifact and the building's stored readings.

The math is service.ml.inspect's; this module finds the version, rebuilds its model from the
artifact and its frame from the readings of its data window (on the building's clock, as the
training did), and keeps both in a small in-process LRU keyed by (building, version): a
version's artifact never changes, so the entry never goes stale. Whether the stored readings
still hash to the version's digest (a late reading may have corrected one) is reported with
every view.

``window`` is a 0-based index among the version's test windows (those whose horizon lies in
the test split of its data window, one per 15-minute step); the default is the last one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.domain import registry
from service.domain.errors import ConflictError, ErrorDetail, InvalidInputError
from service.domain.lru import LRU
from service.storage.models import Building

DEFAULT_CACHE_SIZE = 8  # a checkpoint and a frame are a few MB at most
DEFAULT_PREDICTION_SAMPLES = 4


@dataclass
class LoadedVersion:
    """A version's rebuilt model, the frame of its data window and its test windows' decision rows."""

    version: int
    model: Any  # service.ml.train.TrainedModel
    frame: Any  # service.ml.data.ReadingsFrame
    test_rows: np.ndarray  # (W,) decision-point rows of the test windows
    digest_matches: bool


class ModelCache(LRU[tuple[str, int], LoadedVersion]):
    """A thread-safe LRU of loaded versions, keyed by (building id, version)."""

    def __init__(self, size: int = DEFAULT_CACHE_SIZE) -> None:
        super().__init__(size)


def load(session: Session, cache: ModelCache, *, building: Building, version: int) -> LoadedVersion:
    """Return the loaded version (from the cache, or rebuilt and cached); NotFoundError if it does not exist."""
    key = (building.id, version)
    hit = cache.get(key)
    if hit is not None:
        return hit
    from service.domain.training_worker import data_digest, frame_of, load_readings
    from service.ml.inspect import test_decision_rows
    from service.ml.train import CheckpointError, load_checkpoint

    mv = registry.get(session, building_id=building.id, version=version, with_artifacts=True)
    if mv.artifacts_pruned_at is not None:
        raise registry.pruned_conflict(mv, "rebuilt for this view")
    try:
        tm = load_checkpoint(mv.artifact)
    except CheckpointError as exc:
        raise ConflictError(f"v{version}'s artifact does not rebuild its model: {exc}") from None
    rows = load_readings(session, building=building, start=mv.data_start, end=mv.data_end)
    if not rows:
        raise ConflictError(f"the readings of v{version}'s data window are gone")
    frame = frame_of(rows, building.timezone)
    item = LoadedVersion(
        version=version,
        model=tm,
        frame=frame,
        test_rows=test_decision_rows(tm, frame),
        digest_matches=data_digest(rows) == mv.data_digest,
    )
    cache.put(key, item)
    return item


def _row(item: LoadedVersion, window: int | None) -> tuple[int, int]:
    n = len(item.test_rows)
    if n == 0:
        raise ConflictError(f"v{item.version} has no complete test window in its stored readings")
    index = n - 1 if window is None else window
    if not 0 <= index < n:
        reason = f"must be within [0, {n - 1}] (the version has {n} test windows)"
        raise InvalidInputError(f"window {window} out of range", [ErrorDetail(field="window", reason=reason)])
    return index, int(item.test_rows[index])


def _info(item: LoadedVersion, index: int, row: int) -> dict[str, Any]:
    return {
        "version": item.version,
        "window": index,
        "n_windows": len(item.test_rows),
        "decision_timestamp": item.frame.iso(row),
        "data_digest_matches": item.digest_matches,
    }


def jacobian(item: LoadedVersion, *, window: int | None = None) -> dict[str, Any]:
    """Return the 96x96 Jacobian dT/du (degC per kW) of one test window."""
    from service.ml import inspect

    index, row = _row(item, window)
    jac = inspect.jacobian(item.model, item.frame, row)
    return {**_info(item, index, row), **{k: jac[k] for k in ("units", "matrix", "min_causal", "max_abs_noncausal")}}


def consistency(item: LoadedVersion, *, window: int | None = None, max_points: int = 500) -> dict[str, Any]:
    """Return one window's TRV trajectories (recorded u, max cooling, no cooling) and the MMD scatter."""
    from service.ml import inspect

    index, row = _row(item, window)
    return {
        **_info(item, index, row),
        "trajectories": inspect.window_trajectories(item.model, item.frame, row),
        "mmd": inspect.mmd_scatter(item.model, item.frame, max_points=max_points),
    }


def predictions(item: LoadedVersion, *, window: int | None = None,
                samples: int = DEFAULT_PREDICTION_SAMPLES) -> dict[str, Any]:
    """Return 96-step predictions vs measured for ``window``, or for ``samples`` evenly spaced test windows."""
    from service.ml import inspect

    n = len(item.test_rows)
    if window is not None:
        indexes = [_row(item, window)[0]]
    elif n == 0:
        indexes = []
    else:
        indexes = sorted({int(i) for i in np.linspace(0, n - 1, min(samples, n)).round()})
    out = []
    for index in indexes:
        row = int(item.test_rows[index])
        traj = inspect.window_trajectories(item.model, item.frame, row)
        out.append({
            "window": index,
            "decision_timestamp": traj["decision_timestamp"],
            "timestamps": traj["timestamps"],
            "measured_c": traj["measured_c"],
            "predicted_c": traj["predicted_c"],
        })
    return {"version": item.version, "n_windows": n, "data_digest_matches": item.digest_matches, "windows": out}
