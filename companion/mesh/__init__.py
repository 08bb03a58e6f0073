"""Zenoh mesh: state messages, the neighbour table, liveliness, staleness and operator commands."""

from companion.mesh.mesh import (
    Mesh,
    MeshConfig,
    MeshError,
    install_signal_handlers,
    mesh_config_for,
    send_operator_command,
)
from companion.mesh.messages import (
    STATE_SIZE,
    AgentState,
    Command,
    CommandGate,
    CommandKind,
    CommandVerdict,
    DecodeError,
    DecodeReason,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    parse_command_name,
)
from companion.mesh.table import COUNTER_NAMES, NeighbourTable, PeerStatus, PeerView

__all__ = [
    "COUNTER_NAMES",
    "STATE_SIZE",
    "AgentState",
    "Command",
    "CommandGate",
    "CommandKind",
    "CommandVerdict",
    "DecodeError",
    "DecodeReason",
    "Mesh",
    "MeshConfig",
    "MeshError",
    "NeighbourTable",
    "PeerStatus",
    "PeerView",
    "decode_command",
    "decode_state",
    "encode_command",
    "encode_state",
    "install_signal_handlers",
    "mesh_config_for",
    "parse_command_name",
    "send_operator_command",
]
