"""The runnable agents behind ``torchrl-sfl train`` / ``eval`` and ``examples/*.py``.

Each recipe is one readable module, top to bottom: its command line (every config field an
option), the environment, the agent, training and the paper's evaluation protocol.

* :mod:`~torchrl_sfl.recipes.sfl_minigrid`: SFL on MiniGrid (``--env minigrid``);
* :mod:`~torchrl_sfl.recipes.sfl_vizdoom`: SFL on ViZDoom (``--env vizdoom``);
* :mod:`~torchrl_sfl.recipes.mss_minigrid`: the MSS baseline on MiniGrid (``--agent mss``).

Shared by them: :mod:`~torchrl_sfl.recipes.options` (config fields as options),
:mod:`~torchrl_sfl.recipes.run_folder` (config, command line, version and git commit of each
run; TorchRL loggers) and :mod:`~torchrl_sfl.recipes.progress` (evaluation progress).
"""
