"""The batched, differentiable four-channel teleoperation simulator (pure JAX)."""

from .channels import BUILTIN_CHANNELS, CHANNEL_NAMES, LearnedChannel
from .params import PARAM_NAMES, Params, load_preset, paper_params, params_from_dict, params_to_toml
from .loop import SIGNALS, Drive, Held, SimConfig, describe_status, rollout, simulate, step
from .shard import simulate_sharded

__all__ = ["BUILTIN_CHANNELS", "CHANNEL_NAMES", "LearnedChannel", "PARAM_NAMES", "Params", "load_preset",
           "paper_params", "params_from_dict", "params_to_toml", "SIGNALS", "Drive", "Held", "SimConfig",
           "describe_status", "rollout", "simulate", "simulate_sharded", "step"]
