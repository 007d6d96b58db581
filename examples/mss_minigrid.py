"""The MSS baseline on MiniGrid (supplement C.6, table 8): ``torchrl-sfl train --agent mss``.

    python examples/mss_minigrid.py --layout fourroom --total-steps 30000 --seed 0
    python examples/mss_minigrid.py --layout multiroom --num-rooms 2 --seed 0
    python examples/mss_minigrid.py --help               # every flag and MSSConfig field

The whole agent (UVFA, DQN + HER replay, farthest-point landmarks, planner-driven policy,
training loop and the paper's evaluation protocol) reads top to bottom in
``torchrl_sfl/recipes/mss_minigrid.py``, which this script runs and ``torchrl-sfl train
--agent mss`` runs too. To change it, copy that file and run your copy with ``python``.
Outputs, resuming and signals: see its docstring.
"""

from torchrl_sfl.recipes.mss_minigrid import main

if __name__ == "__main__":
    main()
