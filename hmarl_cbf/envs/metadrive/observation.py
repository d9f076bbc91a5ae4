"""The ``features`` observation of the driving suite: what a vehicle observes, as one vector.

MetaDrive's ``LidarStateObservation`` spends about half of an env step on its 72-beam lidar
per vehicle. With ``observation="features"`` (the default) MetaDrive's lidar and its side and
lane-line detectors are off, and each vehicle observes MetaDrive's own ego and navigation state
(19 values: speed, steering, heading to the lane, road-side distances, the next two
checkpoints; the tollgate's own state observation has 11) plus the features the safety layer
already has, scaled to about ``[-1, 1]``:

- the ego's Frenet state: ``d / lane_width``, ``ψ``, ``v / 20``, ``10 κ``;
- the road: edges ``d_lo / 10``, ``d_hi / 10``, whether each side is marked, lane index and
  lane count over 4, the route's speed limit ahead ``/ 20``, the distance to the end of an
  ending lane ``/ 50`` (1 where the lane goes on) and the side it escapes to (``-1`` left,
  ``+1`` right, 0 where the lane goes on: the lane change that keeps the vehicle going);
- the ``K`` nearest vehicles and ``O`` nearest booths in the ego's lane frame, each
  ``(Δp / 30, Δd / 10, Δṗ / 20, ḋ / 10, ℓ / 5, w / 5, present)`` (zeros when absent).
"""

from __future__ import annotations

import numpy as np

EGO_DIM, ROAD_DIM, OBJECT_DIM = 4, 9, 7
OBSERVATIONS = ("features", "lidar")


def features_dim(state_dim: int, max_neighbors: int, max_obstacles: int) -> int:
    """Length of the ``features`` observation over MetaDrive's ``state_dim`` ego + navigation values."""
    return state_dim + EGO_DIM + ROAD_DIM + OBJECT_DIM * (max_neighbors + max_obstacles)


def _objects(objects: np.ndarray, mask: np.ndarray, x: np.ndarray, p_dot: np.ndarray) -> np.ndarray:
    """``[A, K · 7]`` relative object features, flat per vehicle (see the module docstring)."""
    out = np.empty((*objects.shape[:2], OBJECT_DIM))
    out[..., 0] = (objects[..., 0] - x[:, None, 0]) / 30.0
    out[..., 1] = (objects[..., 1] - x[:, None, 1]) / 10.0
    out[..., 2] = (objects[..., 2] - p_dot[:, None]) / 20.0
    out[..., 3] = objects[..., 3] / 10.0
    out[..., 4:6] = objects[..., 4:6] / 5.0
    out[..., 6] = 1.0
    out[~mask] = 0.0
    return out.reshape(len(out), objects.shape[1] * OBJECT_DIM)


def feature_observation(state: np.ndarray, x: np.ndarray, lane: np.ndarray, edges: np.ndarray,
                        marked: np.ndarray, speed_limit: np.ndarray, lane_end: np.ndarray, lane_escape: np.ndarray,
                        others: np.ndarray, others_mask: np.ndarray, obstacles: np.ndarray,
                        obstacles_mask: np.ndarray) -> np.ndarray:
    """``[A, features_dim]`` float32 observations of ``A`` vehicles.

    Args:
        state: ``[A, S]`` MetaDrive's ego + navigation state.
        x: ``[A, 5]`` Frenet state; ``lane [A, 4]``, ``edges [A, 2]``, ``marked [A, 2]`` as the
            worker's arrays; ``speed_limit, lane_end [A]`` [m/s], [m] (``inf``: none);
            ``lane_escape [A]`` the escape side (:meth:`~.route.RouteProfiles.escape`).
        others, obstacles: ``[A, K, 6]``, ``[A, O, 6]`` objects with masks ``[A, K]``, ``[A, O]``.
    """
    (A, S), K, O = state.shape, others.shape[1], obstacles.shape[1]
    out = np.empty((A, features_dim(S, K, O)))
    width = np.maximum(lane[:, 2], 1.0)
    p_dot = x[:, 3] * np.cos(x[:, 2]) / np.maximum(1.0 - x[:, 1] * x[:, 4], 0.1)
    out[:, :S] = state
    ego = out[:, S:S + EGO_DIM]
    ego[:, 0], ego[:, 1], ego[:, 2], ego[:, 3] = x[:, 1] / width, x[:, 2], x[:, 3] / 20.0, 10.0 * x[:, 4]
    road = out[:, S + EGO_DIM:S + EGO_DIM + ROAD_DIM]
    road[:, 0:2] = np.clip(edges / 10.0, -3, 3)
    road[:, 2:4] = marked
    road[:, 4:6] = lane[:, 0:2] / 4.0
    road[:, 6] = np.minimum(speed_limit, 30.0) / 20.0
    road[:, 7] = np.minimum(lane_end, 50.0) / 50.0
    road[:, 8] = lane_escape
    at = S + EGO_DIM + ROAD_DIM
    out[:, at:at + OBJECT_DIM * K] = _objects(others, others_mask, x, p_dot)
    out[:, at + OBJECT_DIM * K:] = _objects(obstacles, obstacles_mask, x, p_dot)
    return out.astype(np.float32)
