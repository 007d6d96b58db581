"""``python -m torchrl_sfl.plotting <kind> ...``: pictures of SFL runs, headless.

Kinds (docs/plotting.md shows each picture and how it maps to the paper's figures):

* ``curves RUN [RUN ...] --out curves.png``: evaluation success per level against env steps
  from runs' CSV logs, every seed thin, the mean thick (``--metric`` picks other scalars);
* ``graph RUN --out graph.png [--episode]``: the landmark graph over the map, landmarks
  coloured by visits, edges by their traversal success estimate; ``--episode`` adds an
  evaluation episode and its plan;
* ``sfs RUN --out sfs.png [--landmark K | --source X,Y[,DIR]]``: SFS from one state to every
  place (supplement figure 7);
* ``video RUN --out episode.gif``: a GIF of an evaluation episode, the agent's view beside the
  map with its plan.

``RUN`` is a run folder: the ``--out`` of ``examples/sfl_minigrid.py``, or a ``seed<k>``
folder of ``examples/sfl_vizdoom.py``; ``curves`` also takes folders holding runs. Errors (a
missing folder, checkpoint or log, a bad place) are one line on stderr naming the path and
the fix, exit status 1.

Example:
    >>> import tempfile
    >>> main(["graph", tempfile.mkdtemp(), "--out", "graph.png"])  # prints the error to stderr
    1
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser"]

PROG = "python -m torchrl_sfl.plotting"


def _episode_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--start", default=None, metavar="POSE",
                   help="start pose: MiniGrid x,y[,dir]; ViZDoom x,y[,angle] (default: the evaluation task's)")
    p.add_argument("--goal", default=None, metavar="POS",
                   help="goal: MiniGrid x,y; ViZDoom x,y[,angle] (default: the evaluation task's)")
    p.add_argument("--level", default=None,
                   help="ViZDoom: the evaluation level whose first pair is the task (default: the hardest)")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's seed)")
    p.add_argument("--max-steps", type=int, default=None, help="cut the episode's step budget to this")


def build_parser() -> argparse.ArgumentParser:
    """The command's parser (one subcommand per picture)."""
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\nExample:")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND")

    c = sub.add_parser("curves", help="learning curves from CSV logs",
                       description="Evaluation success per level against env steps: every run thin, the mean "
                                   "of a group (a layout's seed<k> folders) thick, one panel per group.")
    c.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders, or folders holding them")
    c.add_argument("--out", required=True, help="the image to write, e.g. docs/images/curves_minigrid.png")
    c.add_argument("--metric", action="append", default=None, metavar="NAME",
                   help="a logged scalar or pattern (repeatable), e.g. eval/success/easy, 'eval/success/*', "
                        "eval_success, train/loss_sf (default: every eval/success/* level, else eval_success, "
                        "else eval/success_rate)")
    c.add_argument("--title", default=None)
    c.add_argument("--scale", type=float, default=100.0, help="multiply values by this (default 100: a fraction "
                   "as %%)")
    c.add_argument("--ylabel", default="success (%)")
    c.add_argument("--no-ylim", action="store_true", help="fit the y axis to the data instead of 0-100")
    c.add_argument("--dpi", type=int, default=120)

    g = sub.add_parser("graph", help="the landmark graph over the map",
                       description="The landmark graph at the landmarks' true positions over the map: nodes "
                                   "coloured by visits, edges by their success estimate N_s / (N_s + N_f).")
    g.add_argument("run", metavar="RUN_DIR")
    g.add_argument("--out", required=True, help="the image to write, e.g. graph.png")
    g.add_argument("--edge-color", default="success", choices=["success", "transitions", "failures"])
    g.add_argument("--labels", action="store_true", help="write each landmark's slot beside it")
    g.add_argument("--cut", action="store_true",
                   help="also draw, dotted, the landmark pairs with transitions and failures that are not edges "
                        "(the ones the failure filter cut)")
    g.add_argument("--episode", action="store_true", help="run one evaluation episode and draw it with its plan")
    _episode_flags(g)
    g.add_argument("--title", default=None)
    g.add_argument("--dpi", type=int, default=100)

    s = sub.add_parser("sfs", help="SFS from one state to every place (supplement figure 7)",
                       description="Every place shaded by its SFS to one source state, with the run's trained "
                                   "SF network (ViZDoom with a frame encoder renders each place in an engine).")
    s.add_argument("run", metavar="RUN_DIR")
    s.add_argument("--out", required=True, help="the image to write, e.g. sfs.png")
    src = s.add_mutually_exclusive_group()
    src.add_argument("--landmark", type=int, default=None, metavar="K", help="the source is landmark slot K")
    src.add_argument("--source", default=None, metavar="POSE",
                     help="the source place: MiniGrid x,y[,dir]; ViZDoom x,y[,angle] (default: the task's start)")
    s.add_argument("--heading", type=float, default=0.0,
                   help="the heading every place is seen with: MiniGrid 0..3 (0 faces +x), ViZDoom degrees")
    s.add_argument("--resolution", type=float, default=32.0, help="ViZDoom: place grid in map units (default 32)")
    s.add_argument("--no-landmarks", action="store_true", help="do not mark the landmarks")
    s.add_argument("--title", default=None)
    s.add_argument("--dpi", type=int, default=100)

    v = sub.add_parser("video", help="a GIF of one evaluation episode",
                       description="One evaluation episode as a GIF: the agent's view beside the map with the "
                                   "graph, the trajectory, the plan and the goal.")
    v.add_argument("run", metavar="RUN_DIR")
    v.add_argument("--out", required=True, help="the GIF to write, e.g. episode.gif")
    _episode_flags(v)
    v.add_argument("--fps", type=float, default=6.0)
    v.add_argument("--max-frames", type=int, default=120, help="at most this many frames, spread over the episode")
    v.add_argument("--dpi", type=int, default=80)
    return p


def _place(world, text: str | None):
    return None if text is None else world.parse_place(text)


def _curves(args) -> str:
    from torchrl_sfl.plotting.curves import load_curves, plot_curves, summary_lines

    curves = load_curves(args.runs, args.metric)
    out = plot_curves(curves, args.out, title=args.title, scale=args.scale, ylabel=args.ylabel,
                      ylim=None if args.no_ylim else (0, 100), dpi=args.dpi)
    return "\n".join([*summary_lines(curves, scale=args.scale), f"wrote {out}"])


def _episode(run, args, *, frames: bool):
    from torchrl_sfl.plotting.episode import record_episode

    return record_episode(run, start=_place(run.world, args.start), goal=_place(run.world, args.goal),
                          level=args.level, seed=args.seed, max_steps=args.max_steps, frames=frames)


def _outcome(ep) -> str:
    return (f"episode {list(ep.task.start)} -> {list(ep.task.goal)}: {ep.steps} steps, "
            f"{'reached the goal' if ep.success else 'did not reach the goal'}")


def _graph(args) -> str:
    from torchrl_sfl.plotting.graph_map import plot_graph
    from torchrl_sfl.plotting.runs import load_run

    run = load_run(args.run)
    lines = [run.describe()]
    episode = _episode(run, args, frames=False) if args.episode else None
    if episode is not None:
        lines.append(_outcome(episode))
    out = plot_graph(run, args.out, edge_color=args.edge_color, episode=episode, labels=args.labels,
                     cut=args.cut, title=args.title, dpi=args.dpi)
    return "\n".join([*lines, f"wrote {out}"])


def _sfs(args) -> str:
    from torchrl_sfl.plotting.runs import load_run
    from torchrl_sfl.plotting.sfs_map import plot_sfs_map, sfs_to_places

    run = load_run(args.run)
    m = sfs_to_places(run, landmark=args.landmark, source=_place(run.world, args.source), heading=args.heading,
                      resolution=args.resolution)
    out = plot_sfs_map(run, m, args.out, landmarks=not args.no_landmarks, title=args.title, dpi=args.dpi)
    return (f"{run.describe()}\nSFS from {m.source} to {len(m.places)} places: {m.values.min():.3f} to "
            f"{m.values.max():.3f}\nwrote {out}")


def _video(args) -> str:
    from torchrl_sfl.plotting.runs import load_run
    from torchrl_sfl.plotting.video import frame_indices, write_episode_gif

    run = load_run(args.run)
    frame_indices(2, args.max_frames)  # checks --max-frames before the episode runs
    if not args.fps > 0:
        raise ValueError(f"--fps {args.fps}: frames per second must be > 0")
    episode = _episode(run, args, frames=True)
    out = write_episode_gif(run, episode, args.out, fps=args.fps, max_frames=args.max_frames, dpi=args.dpi)
    n = len(frame_indices(episode.steps + 1, args.max_frames))
    return f"{run.describe()}\n{_outcome(episode)}\nwrote {out} ({n} frames)"


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns its exit status (0: the picture was written).

    Args:
        argv: the arguments after the command's name (default ``sys.argv[1:]``), e.g.
            ``["graph", "runs/sfl_minigrid", "--out", "graph.png"]``.

    Returns:
        0 on success (and for ``--help``); 1 when a run folder, checkpoint, log or argument is
        wrong (one line on stderr naming it and the fix); 2 for a malformed command line
        (argparse's usage message on stderr).
    """
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help, or argparse's usage error: its status, as a return value
        return e.code if isinstance(e.code, int) else 0 if e.code is None else 2
    try:
        text = {"curves": _curves, "graph": _graph, "sfs": _sfs, "video": _video}[args.kind](args)
    except (FileNotFoundError, ValueError) as e:
        print(f"{PROG} {args.kind}: error: {e}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as e:
        if e.name not in ("matplotlib", "PIL"):
            raise
        print(f"{PROG} {args.kind}: error: {e.name} is not installed: pip install 'torchrl-sfl[plot]' "
              "(or pip install matplotlib)", file=sys.stderr)
        return 1
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
