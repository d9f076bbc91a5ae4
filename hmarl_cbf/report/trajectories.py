"""Trajectory files: the arrays of :func:`~hmarl_cbf.rollout.run_episodes` as ``.npz``.

Keys: ``positions [E, T, N, 2]``, ``headings [E, T, N]``, ``alive [E, T, N]``,
``skills [E, T, N]``, ``qp_feasible [E, T, N]`` (pre-step states ``s_0..s_{T−1}``),
``skill_names [S]`` (the skills' names, by index),
``final_positions [E, N, 2]``, ``goals [E, N, 2]``, ``obstacle_centers [E, O, 2]``,
``obstacle_sizes [E, O, 2]``, ``obstacle_angles [E, O]``, ``agent_radius``, ``area_size``
(LiDAR suite); ``lane_polylines [P, 2]`` (lane edges, NaN-separated), ``vehicle_length``,
``vehicle_width`` and optionally ``frames [F, H, W, 3]`` (driving suite). The top-down
``frames`` are not written to ``.npz`` (they are for videos).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COMMON = ("positions", "headings", "alive", "skills", "qp_feasible")
LIDAR = ("final_positions", "goals", "obstacle_centers", "obstacle_sizes", "obstacle_angles", "agent_radius",
         "area_size")
DRIVING = ("lane_polylines", "vehicle_length", "vehicle_width")


def _missing(traj) -> list[str]:
    return [k for k in COMMON + (DRIVING if "lane_polylines" in traj else LIDAR) if k not in traj]


def save_trajectories(path: str | Path, traj: dict[str, np.ndarray]) -> None:
    """Write atomically (a temporary file renamed into place)."""
    missing = _missing(traj)
    if missing:
        raise ValueError(f"trajectories lack {missing}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **{k: v for k, v in traj.items() if k != "frames"})
    tmp.replace(path)


def load_trajectories(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        traj = {k: data[k] for k in data.files}
    missing = _missing(traj)
    if missing:
        raise ValueError(f"{path} is not a trajectory file (missing {missing}); write one with "
                         "`hmarl rollout --trajectories FILE.npz`")
    return traj
