"""A short GIF of one evaluation episode: what the agent sees beside the map with its plan.

Left: the agent's view of each step (ViZDoom: the newest first-person frame; MiniGrid: the
grid as MiniGrid renders it, the goal cell green). Right: the map from above with the
landmark graph (grey), the trajectory so far (purple), the agent (a dot), the goal (a star),
the landmark the goal is linked to (a ring) and the current plan (black dashes, from the
landmark the agent is localised at through its waypoint to its target; none while it
explores or heads for the goal itself). The title gives the step, the policy's mode and the
outcome. Frames are written with Pillow (which matplotlib requires), looping, the last frame
held for a second.

Example:
    >>> from torchrl_sfl.plotting.runs import load_run
    >>> from torchrl_sfl.plotting.episode import record_episode
    >>> run = load_run("runs/sfl_minigrid")  # doctest: +SKIP
    >>> write_episode_gif(run, record_episode(run, frames=True), "episode.gif")  # doctest: +SKIP
    PosixPath('episode.gif')

Command::

    python -m torchrl_sfl.plotting video runs/sfl_minigrid --out episode.gif
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["write_episode_gif", "video_frame_size", "frame_indices"]

#: figure size (inches) and resolution of a GIF frame
FIGSIZE = (9.0, 4.5)
DPI = 80


def video_frame_size(*, dpi: int = DPI) -> tuple[int, int]:
    """``(width, height)`` in pixels of a :func:`write_episode_gif` frame."""
    return round(FIGSIZE[0] * dpi), round(FIGSIZE[1] * dpi)


def frame_indices(n_states: int, max_frames: int) -> list[int]:
    """At most ``max_frames`` of ``n_states`` states, evenly spread, the first and last kept.

    Example:
        >>> frame_indices(5, 10), frame_indices(101, 5)
        ([0, 1, 2, 3, 4], [0, 25, 50, 75, 100])
    """
    if max_frames < 2:
        raise ValueError(f"max_frames={max_frames}: a GIF needs at least 2 frames")
    if n_states <= max_frames:
        return list(range(n_states))
    return sorted({int(round(v)) for v in np.linspace(0, n_states - 1, max_frames)})


def write_episode_gif(
    run,
    episode,
    out: str | os.PathLike,
    *,
    fps: float = 6.0,
    max_frames: int = 120,
    dpi: int = DPI,
) -> Path:
    """Write an episode (recorded with ``frames=True``) as a GIF.

    Args:
        run: the :class:`~torchrl_sfl.plotting.runs.TrainedRun` the episode ran.
        episode: :func:`~torchrl_sfl.plotting.episode.record_episode`'s result, with frames.
        out: the ``.gif`` to write; folders are made.
        fps: frames per second.
        max_frames: at most this many frames, spread over the episode (:func:`frame_indices`).
        dpi: resolution; each frame is :func:`video_frame_size` pixels.

    Returns:
        ``out`` as a ``Path``.

    Raises:
        ValueError: an episode recorded without frames, or ``fps <= 0``.
    """
    if not episode.frames:
        raise ValueError("the episode was recorded without frames: record_episode(run, frames=True)")
    if not fps > 0:
        raise ValueError(f"fps={fps}: frames per second must be > 0")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from torchrl_sfl.plotting.episode import MODE_NAMES
    from torchrl_sfl.plotting.maps import plot_landmark_graph

    world, graph = run.world, run.graph
    pos = run.landmark_positions()
    adj = graph.adjacency | graph.adjacency.T
    edges = adj.triu(diagonal=1).nonzero().cpu().numpy()
    fig, (ax_view, ax_map) = plt.subplots(1, 2, figsize=FIGSIZE, dpi=dpi, gridspec_kw={"width_ratios": [1, 1]})
    view = ax_view.imshow(episode.frames[0], interpolation="nearest")
    ax_view.set_axis_off()
    task = episode.task
    world.draw(ax_map, start=list(task.start), goal=list(task.goal))
    plot_landmark_graph(ax_map, pos, edges, node_color="lightgrey", edge_color="grey", node_size=14.0)
    ax_map.set_xlabel("")
    ax_map.set_ylabel("")
    (trail,) = ax_map.plot([], [], "-", color="tab:purple", lw=2.0, zorder=9)
    (plan_line,) = ax_map.plot([], [], "--", color="black", lw=2.0, zorder=10)
    (agent,) = ax_map.plot([], [], "o", color="tab:purple", ms=9, mec="white", mew=1.5, zorder=11)
    (goal_lm,) = ax_map.plot([], [], "o", ms=13, mfc="none", mec="tab:red", mew=2, zorder=10)
    title = fig.suptitle("", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    moving = (view, trail, plan_line, goal_lm, agent, title)
    for artist in moving:  # drawn per frame over a background drawn once
        artist.set_animated(True)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    images, n = [], episode.steps
    for t in frame_indices(n + 1, max_frames):
        view.set_data(episode.frames[t])
        trail.set_data(episode.positions[: t + 1, 0], episode.positions[: t + 1, 1])
        agent.set_data([episode.positions[t, 0]], [episode.positions[t, 1]])
        k = min(t, n - 1)
        plan = episode.plans[k] if t < n else []
        if plan:
            p = pos[np.asarray(plan, int)]
            pts = np.concatenate([episode.positions[t : t + 1], p[1:] if len(p) > 1 else p])
            plan_line.set_data(pts[:, 0], pts[:, 1])
        else:
            plan_line.set_data([], [])
        g = int(episode.goal_landmarks[k])
        goal_lm.set_data(*(([pos[g, 0]], [pos[g, 1]]) if 0 <= g < len(pos) else ([], [])))
        if t < n:
            state = f"{MODE_NAMES[int(episode.modes[t])]} mode"
            if episode.modes[t] == 0 and episode.targets[t] >= 0:
                state += f", waypoint {int(episode.waypoints[t])}, target {int(episode.targets[t])}"
        else:
            state = "reached the goal" if episode.success else "budget spent"
        title.set_text(f"{world.name}, {run.frames} env steps: step {t}/{n}, {state}")
        fig.canvas.restore_region(background)
        for artist in moving:
            fig.draw_artist(artist)
        images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
    plt.close(fig)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame_ms = int(round(1000.0 / fps))
    durations = [frame_ms] * (len(images) - 1) + [max(frame_ms, 1000)]
    images[0].save(out, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=False)
    return out
