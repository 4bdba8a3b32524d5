"""Vehicle gateway: the MAVLink link to ArduSub, command arbitration by mode, failsafes."""

from shared.registry import RestartPolicy, ServiceSpec

SERVICE = ServiceSpec(
    name="vehicle_gateway",
    module="services.vehicle_gateway.service",
    description="MAVLink link to the ROV (ArduSub): telemetry, MANUAL_CONTROL at 25 Hz by mode, failsafes",
    order=20,
    cli="services.vehicle_gateway.cli:register",
    restart=RestartPolicy(initial_backoff_s=0.3, max_backoff_s=5.0),
)
