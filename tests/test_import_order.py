"""Every subpackage imports on its own, first (no import cycle depends on which comes first)."""

from __future__ import annotations

import subprocess
import sys

import pytest

SUBPACKAGES = ["agents", "envs", "evaluation", "landmarks", "modules", "objectives", "plotting", "policies",
               "pretraining", "recipes", "sweep", "transforms"]


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_a_subpackage_imports_first_in_a_fresh_interpreter(name):
    proc = subprocess.run([sys.executable, "-c", f"import torchrl_sfl.{name}"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_oracle_agent_settings_are_the_fixed_feature_settings():
    from torchrl_sfl.agents.config import FIXED_FEATURE_AGENT_SETTINGS
    from torchrl_sfl.modules.oracle import ORACLE_AGENT_SETTINGS

    assert ORACLE_AGENT_SETTINGS is FIXED_FEATURE_AGENT_SETTINGS
