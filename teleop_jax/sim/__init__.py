"""The batched, differentiable four-channel teleoperation simulator (pure JAX)."""

from .channels import (ChannelBase, DelayLineChannel, PortAction, Ports, StepSystem, WindowChannel, freeze, modified_wave,
                       original_wave, pure_delay)
from .loop import (AGE_SIGNALS, RECEIVED_SIGNALS, SIGNALS, Drive, Held, SimConfig, check_drive, default_channel, describe_status,
                   Tally, rollout, simulate, simulate_tally, step, tally_rollout)
from .params import PARAM_NAMES, Params, load_preset, paper_params, params_from_dict, params_to_toml
from .packets import Bernoulli, GilbertElliott, PacketNetwork, Packets, Trace
from .passivity import PassivityControlled
from .realtime import Stepper, use_one_core
from .shard import simulate_sharded

__all__ = ["ChannelBase", "DelayLineChannel", "PortAction", "Ports", "StepSystem", "WindowChannel", "freeze", "modified_wave",
           "original_wave", "pure_delay", "AGE_SIGNALS", "RECEIVED_SIGNALS", "SIGNALS", "Drive", "Held", "SimConfig", "check_drive",
           "default_channel", "describe_status", "Tally", "rollout", "simulate", "simulate_tally", "step", "tally_rollout", "PARAM_NAMES", "Params",
           "load_preset", "paper_params", "params_from_dict", "params_to_toml", "PassivityControlled", "Bernoulli", "GilbertElliott", "PacketNetwork", "Packets", "Trace", "Stepper",
           "use_one_core",
           "simulate_sharded"]
