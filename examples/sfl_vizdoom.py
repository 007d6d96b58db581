"""Train and evaluate SFL on ViZDoom with features learned in-project: ``torchrl-sfl train --env vizdoom``.

    python examples/sfl_vizdoom.py                       # demo: generated 5x5 maze, ~10 min
    python examples/sfl_vizdoom.py --wad ../shared/maps/sptm/deepmind_small.wad_manymaps_test.wad \\
        --map map05 --protocol fixed --frames 200000     # Test-1, fixed spawn (disc protocol)
    python examples/sfl_vizdoom.py --encoder oracle      # diagnostic: features of the true pose
    python examples/sfl_vizdoom.py --help                # every flag and SFLConfig field

The agent itself (the protocol's tasks, encoder, SF network, landmark graph, frontier policy,
training loop, evaluation and ground-truth diagnostics) reads top to bottom in
``torchrl_sfl/recipes/sfl_vizdoom.py``, which this script runs and ``torchrl-sfl train --env
vizdoom`` runs too. To change it, copy that file and run your copy with ``python``. Outputs,
resuming, signals and the encoders: see its docstring.
"""

from torchrl_sfl.recipes.sfl_vizdoom import main

if __name__ == "__main__":
    main()
