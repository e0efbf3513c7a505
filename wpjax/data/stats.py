"""Statistics of play data: how much contact, how widely objects travel and turn.

Used by ``eval/play_data.py`` to check that the play policy explores like a person would
(issue targets for push-T: contact in >=30% of steps, the T's position in >=80% of the cells of
a 10x10 grid of the board, each of 12 yaw bins holding >=3% of the frames).
"""

from __future__ import annotations

import numpy as np

# Cubes look the same after a quarter turn, so their yaw is binned modulo pi/2.
_YAW_PERIOD = {"push_t": 2 * np.pi, "push_cubes": np.pi / 2, "push_chain": 2 * np.pi}


def object_tracks(scene_name: str, poses: np.ndarray) -> dict[str, np.ndarray]:
    """Per object, a ``[N, 3]`` track of (x, y, yaw) summarising its pose.

    The T and each cube: its body pose. The chain: the mean of its link centres, and the
    direction from its first to its last link.
    """
    poses = np.asarray(poses, np.float64)
    if scene_name == "push_t":
        return {"t": poses[:, 0]}
    if scene_name == "push_cubes":
        return {f"cube{i}": poses[:, i] for i in range(poses.shape[1])}
    if scene_name == "push_chain":
        centre = poses[:, :, :2].mean(1)
        d = poses[:, -1, :2] - poses[:, 0, :2]
        return {"chain": np.concatenate([centre, np.arctan2(d[:, 1], d[:, 0])[:, None]], -1)}
    raise ValueError(f"unknown scene {scene_name!r}")


def play_statistics(scene_name: str, poses: np.ndarray, contact: np.ndarray,
                    actions: np.ndarray, board_half: float, grid: int = 10,
                    yaw_bins: int = 12) -> list[dict]:
    """One flat record per object.

    Args:
        scene_name: the scene the data came from.
        poses: ``[N, n_bodies, 3]``.
        contact: ``bool [N, n_objects]`` pusher-object contact per step.
        actions: ``[N, 2]`` commanded velocities (m/s).
        board_half: half-width of the board interior (m).
        grid: cells per side of the position grid.
        yaw_bins: number of yaw bins over the object's symmetry period.
    """
    contact = np.asarray(contact, bool)
    speed = np.linalg.norm(np.asarray(actions, np.float64), axis=-1)
    rows = []
    tracks = object_tracks(scene_name, poses)
    for k, (name, tr) in enumerate(tracks.items()):
        h, _, _ = np.histogram2d(tr[:, 0], tr[:, 1], bins=grid,
                                 range=[[-board_half, board_half]] * 2)
        period = _YAW_PERIOD[scene_name]
        yaw = np.mod(tr[:, 2] + period / 2, period) - period / 2
        yh, _ = np.histogram(yaw, bins=yaw_bins, range=(-period / 2, period / 2))
        yfrac = yh / max(1, yh.sum())
        step = np.linalg.norm(np.diff(tr[:, :2], axis=0), axis=-1)
        obj_contact = contact[:, min(k, contact.shape[1] - 1)]
        rows.append({
            "scene": scene_name,
            "object": name,
            "steps": int(len(tr)),
            "contact_any_frac": float(contact.any(-1).mean()),
            "contact_object_frac": float(obj_contact.mean()),
            "grid_cells_visited_frac": float((h > 0).mean()),
            "yaw_bin_min_frac": float(yfrac.min()),
            "yaw_bin_max_frac": float(yfrac.max()),
            "yaw_period_rad": float(period),
            "object_moving_frac": float((step > 1e-3).mean()),
            "action_speed_mean_m_per_s": float(speed.mean()),
            "action_speed_p90_m_per_s": float(np.quantile(speed, 0.9)),
        })
    return rows
