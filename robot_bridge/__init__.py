"""tlfd robot bridge: a simulated NAO (pybullet) or a real one (NAOqi) behind a local
WebSocket/JSON protocol, with a viser 3D view. See ``robot_bridge/README.md``.

The backend uses ``BridgeClient`` (``robot_bridge.client``) and starts the process with
``python -m robot_bridge`` or ``serve_bridge`` (``robot_bridge.server``). Nothing here
imports the backend.
"""

from robot_bridge.client import BridgeClient, BridgeCommandError, BridgeTimeout, BridgeUnavailable
from robot_bridge.protocol import PROTOCOL
from robot_bridge.robot import Behavior, Robot, RobotMode, RobotState, Utterance
from robot_bridge.server import run_bridge, serve_bridge

__all__ = [
    "PROTOCOL",
    "Behavior",
    "BridgeClient",
    "BridgeCommandError",
    "BridgeTimeout",
    "BridgeUnavailable",
    "Robot",
    "RobotMode",
    "RobotState",
    "Utterance",
    "run_bridge",
    "serve_bridge",
]
