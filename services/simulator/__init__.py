"""Simulator: an ArduSub-compatible simulated BlueROV2 over a seabed of organisms, with an underwater camera."""

from shared.registry import Input, RestartPolicy, ServiceSpec

SERVICE = ServiceSpec(
    name="simulator",
    module="services.simulator.service",
    description="simulated BlueROV2 (ArduSub MAVLink on tcp:127.0.0.1:5760), net-cage seabed, camera at 30 Hz",
    order=10,
    cli="services.simulator.cli:register",
    restart=RestartPolicy(initial_backoff_s=0.5),
    ready_after_s=5.0,
    # MAVLink (not the bus) carries the vehicle's commands and telemetry; the one topic it reads is
    # the detector's answers to its frames, which lockstep waits for (the world free-runs without them).
    inputs=(Input("detector/detections", "callback", optional=True, note="lockstep: the answers to its frames"),),
    outputs=("camera/forward", "camera/down", "sim/truth", "sim/contact", "capture/event"),
)
