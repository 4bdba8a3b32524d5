"""Simulator: an ArduSub-compatible simulated BlueROV2 over a seabed of organisms, with an underwater camera."""

from shared.registry import RestartPolicy, ServiceSpec

SERVICE = ServiceSpec(
    name="simulator",
    module="services.simulator.service",
    description="simulated BlueROV2 (ArduSub MAVLink on tcp:127.0.0.1:5760), net-cage seabed, camera at 30 Hz",
    order=10,
    cli="services.simulator.cli:register",
    restart=RestartPolicy(initial_backoff_s=0.5),
    ready_after_s=5.0,
    # MAVLink (not the bus) carries the vehicle's commands and telemetry: it reads no topic.
    outputs=("camera/forward", "camera/down", "sim/truth", "sim/contact", "capture/event"),
)
