"""agents"""
from torchrl_sfl.agents.mss import (  # noqa: F401 (issue 4, MSS)
    MSS_PRESETS,
    MSSConfig,
    MSSTrainer,
    evaluate_mss,
    make_mss_env,
)
