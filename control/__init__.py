"""Track-guidance control of the running gear: the cascaded controller and its design.

control.cascade holds the real-time controller (pure Python floats, no numpy);
control.design the gain design and verification on the linear model (numpy/scipy,
never imported by the control loop).
"""

from roller_rig.control.cascade import (
    RESET_BRIDGE,
    RESET_STATE,
    BridgeOutput,
    BridgeState,
    CascadeOutput,
    CascadeState,
    ControllerParams,
    load_controller_params,
    reset_state,
    step,
    step_bridge,
)

__all__ = [
    "RESET_BRIDGE",
    "RESET_STATE",
    "BridgeOutput",
    "BridgeState",
    "CascadeOutput",
    "CascadeState",
    "ControllerParams",
    "load_controller_params",
    "reset_state",
    "step",
    "step_bridge",
]
