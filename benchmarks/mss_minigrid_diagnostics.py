"""Diagnose a trained MSS MiniGrid agent from its checkpoint, against ground truth.

Reads the run directory of ``examples/mss_minigrid.py`` (``--log-dir/mss_<layout>_seed<seed>/``,
holding ``checkpoint.pt``: the UVFA, the replay, the landmark graph and the run's flags) and
prints what a baseline author checks before a success rate
(:mod:`torchrl_sfl.evaluation.mss_diagnostics`):

* the UVFA distance against the exact step count over every pair of poses (cell, heading) of
  the layout, doors open: Pearson and Spearman correlations, mean error, share of negative
  distances, mean UVFA distance per true distance, start -> goal distance; how often the
  greedy action starts a shortest path or does nothing, beside a random action;
* the share of no-op transitions in the replay (whole replay and its last 5K), per action;
* goal coverage: replay states equal to the goal observation, on the goal cell, within
  ``--radius`` moves of it; distinct cells visited;
* the landmarks' cells and the trusted edges of the graph.

    python benchmarks/mss_minigrid_diagnostics.py runs/mss_minigrid/mss_fourroom_seed0
    python benchmarks/mss_minigrid_diagnostics.py runs/mss_minigrid/mss_fourroom_seed0 --json diag.json

Ground truth is read from the env for these metrics only; the agent never sees it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage

from torchrl_sfl.agents import load_checkpoint, parse_overrides, read_checkpoint_meta
from torchrl_sfl.agents.mss import MSS_RULES, MSSConfig, make_mss_planner
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation.mss_diagnostics import mss_diagnostics, noop_share
from torchrl_sfl.modules.uvfa import UVFANetwork


def _overrides(items: list[str]) -> dict:
    """The run's recorded ``--set`` items (``format_overrides`` spelling) back as overrides."""
    return parse_overrides(list(items), owner="MSSConfig", rules=MSS_RULES)


def load_run(run_dir: Path) -> tuple[MSSConfig, MiniGridGoalEnv, UVFANetwork, object, object, dict]:
    """``(config, env, uvfa, planner, replay tensordict, run args)`` of an example run directory.

    Raises:
        FileNotFoundError: no ``checkpoint.pt`` in ``run_dir``.
    """
    ckpt = run_dir / "checkpoint.pt" if run_dir.is_dir() else run_dir
    if not ckpt.exists():
        raise FileNotFoundError(f"no checkpoint at {ckpt}: pass a run directory of examples/mss_minigrid.py "
                                "(--log-dir/mss_<layout>_seed<seed>) or its checkpoint.pt")
    run = read_checkpoint_meta(ckpt).get("run_args", {})
    layout = run.get("--layout", "fourroom")
    # checkpoints written before --preset ran the earlier rules: the layout's -legacy preset
    preset = run.get("--preset") or f"{layout}-legacy"
    cfg = MSSConfig.preset(preset, **_overrides(run.get("--set") or []))
    if layout == "fourroom":
        env = MiniGridGoalEnv(layout="fourroom")
    else:
        env = MiniGridGoalEnv(layout="multiroom", num_rooms=run["--num-rooms"], layout_seed=run["--seed"])
    sd = load_checkpoint(ckpt)
    obs_shape = tuple(env.observation_spec["pixels"].shape)
    uvfa = UVFANetwork(obs_shape[0], num_actions=env.num_actions, hidden=cfg.hidden, feature_dim=cfg.feature_dim)
    uvfa.load_state_dict(sd["uvfa"])
    planner = make_mss_planner(cfg, obs_shape)
    planner.load_state_dict(sd["planner"])
    storage = LazyTensorStorage(cfg.buffer_size)
    storage.load_state_dict(sd["replay"]["_storage"])
    replay = storage[: len(storage)]
    return cfg, env, uvfa, planner, replay, run


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path, help="a run directory of examples/mss_minigrid.py (or its checkpoint.pt)")
    p.add_argument("--radius", type=int, default=2, help="'near the goal': at most this many moves between cells")
    p.add_argument("--max-pairs", type=int, default=None, help="pose pairs for the distance report (default: all)")
    p.add_argument("--json", type=Path, default=None, help="also write the diagnostics to this JSON file")
    args = p.parse_args(argv)
    cfg, env, uvfa, planner, replay, run = load_run(args.run_dir)
    uvfa.eval()
    diag = mss_diagnostics(uvfa, planner, replay, env, max_pairs=args.max_pairs, radius=args.radius)
    last = noop_share(replay["pixels"][-5000:], replay["next", "pixels"][-5000:], replay["action"][-5000:],
                      env.num_actions)
    diag["noop_share_last5k"] = last["noop_share"]
    print(f"run {args.run_dir}: {run}; {len(replay)} stored transitions; preset rules: "
          f"planner_rule={cfg.planner_rule}, fps_space={cfg.fps_space}, eps_plan_act={cfg.eps_plan_act}, "
          f"target_clamp={cfg.target_clamp}, forward_coef={cfg.forward_coef}")
    print(f"UVFA distance vs exact steps over {diag['uvfa_pairs']} pose pairs: Pearson {diag['uvfa_pearson']:.3f}, "
          f"Spearman {diag['uvfa_spearman']:.3f}, mean |error| {diag['uvfa_mean_abs_error']:.2f}, "
          f"negative {100 * diag['uvfa_negative_share']:.1f} %")
    print("  mean UVFA distance per true distance: "
          + ", ".join(f"{k}: {v:.1f}" for k, v in diag["uvfa_by_true_distance"].items()))
    print(f"  start -> goal: UVFA {diag['uvfa_start_goal_uvfa']:.1f}, true {diag['uvfa_start_goal_true']} steps "
          f"to the goal pose, {diag['uvfa_start_goal_cell_true']} to the goal cell")
    print(f"  greedy action: starts a shortest path in {100 * diag['uvfa_greedy_optimal_share']:.1f} % of the pairs "
          f"(a random action {100 * diag['uvfa_greedy_random_optimal_share']:.1f} %), does nothing in "
          f"{100 * diag['uvfa_greedy_noop_share']:.1f} % (a random action "
          f"{100 * diag['uvfa_greedy_random_noop_share']:.1f} %)")
    names = ("turn left", "turn right", "forward", "toggle")
    by_action = ", ".join(f"{names[a] if a < len(names) else a}: {100 * s:.0f} % of {100 * f:.0f} %"
                          for a, (s, f) in enumerate(zip(diag["noop_share_by_action"], diag["noop_action_share"])))
    print(f"no-op transitions: {100 * diag['noop_share']:.1f} % of the replay, {100 * last['noop_share']:.1f} % of "
          f"its last 5K; per action (no-op share of the action's share): {by_action}")
    print(f"goal coverage ({diag['goal_states']} achieved states): {diag['goal_exact_goal_obs']} equal the goal "
          f"observation, {diag['goal_at_goal_cell']} on the goal cell, {diag['goal_near_goal']} within "
          f"{args.radius} moves; {diag['goal_cells_visited']} distinct cells")
    if diag.get("landmarks"):
        print(f"landmarks: {diag['landmarks']} at {diag['landmark_distinct_cells']} distinct cells "
              f"{diag['landmark_cells']}; trusted edges {diag['trusted_edges']} of {diag['possible_edges']}; "
              f"nearest landmark {diag['landmark_nearest_landmark_to_goal']} moves from the goal cell")
    if args.json is not None:
        args.json.write_text(json.dumps({"run_dir": str(args.run_dir), "run_args": run, **diag}, indent=1))


if __name__ == "__main__":
    with torch.no_grad():
        main()
