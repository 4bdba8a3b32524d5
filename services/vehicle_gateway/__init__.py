"""Vehicle gateway: the MAVLink link to ArduSub, command arbitration by mode, failsafes."""

from shared.registry import Input, RestartPolicy, ServiceSpec

SERVICE = ServiceSpec(
    name="vehicle_gateway",
    module="services.vehicle_gateway.service",
    description="MAVLink link to the ROV (ArduSub): telemetry, MANUAL_CONTROL at 25 Hz by mode, failsafes",
    order=20,
    cli="services.vehicle_gateway.cli:register",
    restart=RestartPolicy(initial_backoff_s=0.3, max_backoff_s=5.0),
    # Timeouts are the settings' defaults (pilot/servo/policy_timeout_s, mode_stale_s):
    # a command older than its timeout is neutral, never repeated.
    inputs=(
        Input("control/mode", "latest", timeout_s=3.5),
        Input("cmd/pilot", "latest", timeout_s=0.3),
        Input("cmd/servo", "latest", timeout_s=0.3),
        Input("cmd/policy", "latest", timeout_s=0.3, optional=True,
              note="the learned policy's commands (the policy runs on request: silence is neutral)"),
    ),
    outputs=("vehicle/telemetry", "vehicle/event", "vehicle/warning"),
    serves=("vehicle/request",),
)
