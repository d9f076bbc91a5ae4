"""Pictures and videos of episodes (matplotlib, no display needed).

Everything draws from a trajectory dict (:mod:`hmarl_cbf.report.trajectories`); use
:func:`env_snapshot` to draw one env of a live LiDAR batch. Driving-suite trajectories
(they hold ``lane_polylines``) are drawn over the map's lane edges, vehicles as rectangles;
their videos prefer MetaDrive's own top-down frames when the rollout recorded them
(:func:`save_frames`).
"""

from __future__ import annotations

import colorsys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from ..envs.lidar.geometry import rectangle_corners  # noqa: E402


def agent_colors(n: int) -> list[tuple[float, float, float]]:
    """``n`` distinct hues."""
    return [colorsys.hls_to_rgb(i / max(n, 1), 0.45, 0.85) for i in range(n)]


def env_snapshot(env, index: int = 0) -> dict[str, np.ndarray]:
    """One env of a batch as a one-episode, one-step trajectory dict."""
    i = index
    heading = env.headings()[i]
    return {
        "positions": env.states[i, :, :2].cpu().numpy()[None, None],
        "headings": heading.cpu().numpy()[None, None],
        "alive": env.alive[i].cpu().numpy()[None, None],
        "skills": np.zeros((1, 1, env.n_agents), dtype=np.int64),
        "qp_feasible": np.ones((1, 1, env.n_agents), dtype=bool),
        "final_positions": env.states[i, :, :2].cpu().numpy()[None],
        "goals": env.goals[i].cpu().numpy()[None],
        "obstacle_centers": env.centers[i].cpu().numpy()[None],
        "obstacle_sizes": env.sizes[i].cpu().numpy()[None],
        "obstacle_angles": env.angles[i].cpu().numpy()[None],
        "agent_radius": np.array(env.cfg.agent_radius),
        "area_size": np.array(env.cfg.area_size),
    }


def _driving_scene(ax, traj):
    lanes = traj["lane_polylines"]
    ax.plot(lanes[:, 0], lanes[:, 1], color="0.6", lw=0.6)
    lo, hi = np.nanmin(lanes, 0), np.nanmax(lanes, 0)
    pad = 5.0
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    return agent_colors(traj["positions"].shape[2])


def _vehicle(ax, pos, heading, traj, **kw):
    from ..envs.metadrive.frenet import rect_corners

    poly = rect_corners(np.asarray(pos), np.asarray(heading), float(traj["vehicle_length"]),
                        float(traj["vehicle_width"]))
    return ax.add_patch(Polygon(poly, closed=True, **kw))


def _scene(ax, traj, episode: int):
    import torch

    area = float(traj["area_size"])
    ax.set_xlim(0, area)
    ax.set_ylim(0, area)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    corners = rectangle_corners(torch.as_tensor(traj["obstacle_centers"][episode])[None],
                                torch.as_tensor(traj["obstacle_sizes"][episode])[None],
                                torch.as_tensor(traj["obstacle_angles"][episode])[None])[0].numpy()
    for poly in corners:
        ax.add_patch(Polygon(poly, closed=True, color="#8a0000", alpha=0.8))
    r = float(traj["agent_radius"])
    colors = agent_colors(traj["goals"].shape[1])
    for g, c in zip(traj["goals"][episode], colors, strict=True):
        ax.add_patch(Circle(g, r, fill=False, ec=c, lw=1.5, ls="--"))
    return colors, r


def render_frame(ax, traj, episode: int = 0, t: int = 0):
    """Draw step ``t`` of an episode: obstacles, goals (dashed), agents (discs with heading;
    a red edge marks an agent whose QP was infeasible at that step). Driving trajectories:
    lane edges and the alive vehicles."""
    if "lane_polylines" in traj:
        colors = _driving_scene(ax, traj)
        alive, feasible = traj["alive"][episode, t], traj["qp_feasible"][episode, t]
        artists = [_vehicle(ax, traj["positions"][episode, t, i], traj["headings"][episode, t, i], traj, color=c,
                            ec="red" if not feasible[i] else "k", lw=1.0)
                   for i, c in enumerate(colors) if alive[i]]
        ax.set_title(f"t = {t}")
        return artists
    colors, r = _scene(ax, traj, episode)
    pos, head = traj["positions"][episode, t], traj["headings"][episode, t]
    feasible = traj["qp_feasible"][episode, t]
    artists = []
    for i, c in enumerate(colors):
        artists.append(ax.add_patch(Circle(pos[i], r, color=c, ec="red" if not feasible[i] else c, lw=1.5)))
        d = np.array([np.cos(head[i]), np.sin(head[i])]) * r
        artists += ax.plot([pos[i, 0], pos[i, 0] + d[0]], [pos[i, 1], pos[i, 1] + d[1]], color="k", lw=1)
    ax.set_title(f"t = {t}")
    return artists


def render_episode_gif(traj, path: str | Path, episode: int = 0, fps: int = 20, dpi: int = 80) -> None:
    """Animated GIF (``.gif``, Pillow) or MP4 (``.mp4``, needs ffmpeg) of one episode."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=dpi)
    T = traj["positions"].shape[1]

    def update(t):
        ax.clear()
        return render_frame(ax, traj, episode, t)

    anim = FuncAnimation(fig, update, frames=T, interval=1000 / fps, blit=False)
    writer = PillowWriter(fps=fps) if path.suffix.lower() == ".gif" else "ffmpeg"
    anim.save(str(path), writer=writer, dpi=dpi)
    plt.close(fig)


#: Fading trails: lightness from the oldest step (light) to the newest (dark).
TRAIL_LIGHT, TRAIL_DARK = 0.85, 0.30


def skill_colors(n: int) -> list[tuple[float, float, float]]:
    """``n`` skill colours (matplotlib's qualitative ``tab10``, then evenly spaced hues)."""
    base = [tuple(c) for c in plt.get_cmap("tab10").colors]
    return base[:n] if n <= len(base) else base + agent_colors(n - len(base))


def trail_colors(traj, episode: int, steps: list[int], color_by: str = "agent") -> np.ndarray:
    """``[len(steps), N, 3]`` RGB of each agent at each of ``steps``: its own hue
    (``color_by="agent"``) or the hue of the skill it ran at that step (``"skill"``), fading
    from light (the first step) to dark (the last)."""
    if color_by not in ("agent", "skill"):
        raise ValueError(f"color_by must be 'agent' or 'skill', got {color_by!r}")
    n = traj["positions"].shape[2]
    if color_by == "agent":
        hues = np.broadcast_to(np.array(agent_colors(n)), (len(steps), n, 3))
    else:
        palette = np.array(skill_colors(len(skill_labels(traj))))
        hues = palette[np.clip(traj["skills"][episode][steps], 0, len(palette) - 1)]
    out = np.empty((len(steps), n, 3))
    for j in range(len(steps)):
        w = (j + 1) / len(steps)  # 0 → light, 1 → dark
        for i in range(n):
            h, _, sat = colorsys.rgb_to_hls(*hues[j, i])
            out[j, i] = colorsys.hls_to_rgb(h, TRAIL_LIGHT - (TRAIL_LIGHT - TRAIL_DARK) * w, sat)
    return out


def skill_labels(traj) -> list[str]:
    """The skills' names (``skill_names`` of the trajectories), else ``skill 0 .. skill K``."""
    if "skill_names" in traj:
        return [str(x) for x in np.atleast_1d(traj["skill_names"])]
    return [f"skill {k}" for k in range(int(np.max(traj["skills"])) + 1)]


def _skill_legend(ax, traj) -> None:
    from matplotlib.patches import Patch

    names = skill_labels(traj)
    ax.legend(handles=[Patch(color=c, label=name) for c, name in zip(skill_colors(len(names)), names, strict=True)],
              fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=min(len(names), 5), frameon=False)


def trajectory_picture(traj, path: str | Path, episode: int = 0, t: int | None = None, history: int = 10,
                       dpi: int = 120, color_by: str = "agent") -> None:
    """The paper's picture: each agent's last ``history`` positions up to step ``t`` (default
    the last), fading from light (earlier) to dark (later), in the agent's own hue or, with
    ``color_by="skill"``, in the hue of the skill it ran at each step (with a legend)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if "lane_polylines" in traj:
        _driving_trails(traj, path, episode, t, history, dpi, color_by)
        return
    pos = np.concatenate([traj["positions"][episode], traj["final_positions"][episode][None]], 0)
    t = pos.shape[0] - 1 if t is None else t
    fig, ax = plt.subplots(figsize=(5, 5), dpi=dpi)
    _, r = _scene(ax, traj, episode)
    steps = list(range(max(0, t - history + 1), t + 1))
    # the final positions (step T) ran the last step's skill
    shades = trail_colors(traj, episode, [min(k, traj["skills"].shape[1] - 1) for k in steps], color_by)
    for j, k in enumerate(steps):
        for i in range(pos.shape[1]):
            ax.add_patch(Circle(pos[k, i], r, color=shades[j, i], lw=0))
    if color_by == "skill":
        _skill_legend(ax, traj)
    ax.set_title(f"last {len(steps)} positions up to t = {t}")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def _driving_trails(traj, path: Path, episode: int, t: int | None, history: int, dpi: int,
                    color_by: str = "agent") -> None:
    """Fading trails of the vehicles alive at ``t`` over the lane edges (a slot that got a new
    vehicle is drawn from its spawn on)."""
    pos, head, alive = traj["positions"][episode], traj["headings"][episode], traj["alive"][episode]
    t = pos.shape[0] - 1 if t is None else t
    lanes = traj["lane_polylines"]
    span = np.nanmax(lanes, 0) - np.nanmin(lanes, 0) + 10.0
    width = 9.0 if span[0] > 1.5 * span[1] else 6.0  # long maps (merging, bottleneck) wider
    fig, ax = plt.subplots(figsize=(width, max(2.0, width * span[1] / span[0])), dpi=dpi)
    _driving_scene(ax, traj)
    steps = list(range(max(0, t - history + 1), t + 1))
    shades = trail_colors(traj, episode, steps, color_by)
    for i in range(pos.shape[1]):
        if not alive[t, i]:
            continue
        for j, k in enumerate(steps):
            if not alive[k, i] or np.linalg.norm(pos[k, i] - pos[t, i]) > 2 * history:  # another vehicle
                continue
            _vehicle(ax, pos[k, i], head[k, i], traj, color=shades[j, i], lw=0)
    if color_by == "skill":
        _skill_legend(ax, traj)
    ax.set_title(f"last {len(steps)} steps up to t = {t}")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def save_frames(frames: np.ndarray, path: str | Path, fps: int = 10) -> None:
    """Write ``[F, H, W, 3]`` uint8 frames (e.g. MetaDrive's top-down view) as a GIF (Pillow)
    or MP4 (needs ffmpeg)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if len(frames) == 0:
        raise ValueError("no frames were recorded")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return
    fig, ax = plt.subplots(figsize=(frames.shape[2] / 100, frames.shape[1] / 100), dpi=100)
    ax.axis("off")
    im = ax.imshow(frames[0])
    anim = FuncAnimation(fig, lambda k: [im.set_data(frames[k])], frames=len(frames), interval=1000 / fps)
    anim.save(str(path), writer="ffmpeg")
    plt.close(fig)


#: Marker and colour of each vehicle result on the failure map.
RESULT_STYLE = {"crash": ("X", "tab:red"), "out_of_road": ("v", "tab:orange"), "timeout": ("s", "tab:purple"),
                "arrived": ("o", "tab:green")}


def failure_map(trajectories: dict[str, np.ndarray], outcomes: list[dict], path: str | Path,
                show_arrived: bool = False) -> None:
    """Where the vehicles of every episode failed, over the map's lane edges (PNG): one marker
    per failed vehicle at its final position, by result (crash, out of road, timeout; arrivals
    too with ``show_arrived``), with the counts per ``result/cause`` in the legend."""
    fig, ax = plt.subplots(figsize=(7, 7))
    lanes = trajectories.get("lane_polylines") if trajectories else None
    if lanes is not None and len(lanes):
        ax.plot(lanes[:, 0], lanes[:, 1], color="0.6", lw=0.6)
    for result, (marker, color) in RESULT_STYLE.items():
        if result == "arrived" and not show_arrived:
            continue
        rows = [o for o in outcomes if o["result"] == result and o.get("x") is not None and np.isfinite(o["x"])]
        if not rows:
            continue
        causes: dict[str, int] = {}
        for o in rows:
            key = o.get("place") if result == "out_of_road" else o.get("cause")
            causes[str(key)] = causes.get(str(key), 0) + 1
        label = f"{result} ({len(rows)}: " + ", ".join(f"{k} {v}" for k, v in sorted(causes.items())) + ")"
        ax.scatter([o["x"] for o in rows], [o["y"] for o in rows], marker=marker, color=color, s=36,
                   label=label, edgecolors="k", linewidths=0.4, zorder=3)
    ax.set_aspect("equal")
    ax.set_title(f"where vehicles failed ({len(outcomes)} vehicles, "
                 f"{len({o['episode'] for o in outcomes})} episodes)")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
