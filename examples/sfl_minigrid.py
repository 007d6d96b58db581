"""Train and evaluate SFL on MiniGrid (FourRoom 9x9 or MultiRoom-n): ``torchrl-sfl train --env minigrid``.

    python examples/sfl_minigrid.py                          # FourRoom, the preset's budget
    python examples/sfl_minigrid.py --layout multiroom --num-rooms 3 --frames 100000
    python examples/sfl_minigrid.py --help                   # every flag and SFLConfig field

The agent itself (environment, networks, landmark graph, frontier policy, training loop and
the paper's evaluation protocol) reads top to bottom in ``torchrl_sfl/recipes/sfl_minigrid.py``,
which this script runs and ``torchrl-sfl train --env minigrid`` runs too. To change it, copy
that file and run your copy with ``python``. Outputs, resuming and signals: see its docstring.
"""

from torchrl_sfl.recipes.sfl_minigrid import main

if __name__ == "__main__":
    main()
