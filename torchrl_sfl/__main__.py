"""``python -m torchrl_sfl``: the ``torchrl-sfl`` command (:mod:`torchrl_sfl.cli`)."""

from torchrl_sfl.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
