"""Network models: delay processes, CAN frame timing, response-time analysis, bus simulation.

Everything a closed-loop simulation or a campaign needs from the network is re-exported here.
"""

from ncsverify.network.can_bus import (
    BusDelayProcess,
    BusTrace,
    Interferer,
    bus_channel_delays,
    simulate_bus,
    with_interferer,
)
from ncsverify.network.can_config import load_dbc, load_message_set, load_toml
from ncsverify.network.can_frames import bit_time_s, frame_bits, frame_time_s
from ncsverify.network.can_rta import (
    Chain,
    ChainBound,
    Message,
    MessageResponse,
    MessageSet,
    RtaResult,
    chain_bound,
    end_to_end_tau_max,
    response_time_analysis,
    response_time_analysis_tindell,
)
from ncsverify.network.delays import (
    BernoulliLoss,
    ChannelDelays,
    ConstantDelay,
    DelayProcess,
    GilbertElliottLoss,
    MarkovModulatedDelay,
    TraceReplay,
    TruncatedExponentialDelay,
    TruncatedGammaDelay,
    UniformDelay,
    channel_delays_from_config,
    delay_process_from_config,
    two_state_chain,
)

__all__ = [
    "BernoulliLoss",
    "BusDelayProcess",
    "BusTrace",
    "Chain",
    "ChainBound",
    "ChannelDelays",
    "ConstantDelay",
    "DelayProcess",
    "GilbertElliottLoss",
    "Interferer",
    "MarkovModulatedDelay",
    "Message",
    "MessageResponse",
    "MessageSet",
    "RtaResult",
    "TraceReplay",
    "TruncatedExponentialDelay",
    "TruncatedGammaDelay",
    "UniformDelay",
    "bit_time_s",
    "bus_channel_delays",
    "chain_bound",
    "channel_delays_from_config",
    "delay_process_from_config",
    "end_to_end_tau_max",
    "frame_bits",
    "frame_time_s",
    "load_dbc",
    "load_message_set",
    "load_toml",
    "response_time_analysis",
    "response_time_analysis_tindell",
    "simulate_bus",
    "two_state_chain",
    "with_interferer",
]
