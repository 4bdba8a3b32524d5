"""Control plane: FastAPI REST + WebSocket API for modes, arming, pilot input, health, auth."""

from shared.registry import Input, ServiceSpec

SERVICE = ServiceSpec(
    name="control_plane",
    module="services.control_plane.service",
    description="FastAPI control plane on 127.0.0.1:8000 (/api/v1, /docs, operator console at /)",
    order=90,
    inputs=(
        Input("vehicle/telemetry", "latest", timeout_s=2.0, note="telemetry_stale_s: older means no vehicle link"),
        Input("stats", "callback", note="every instance's stats, for GET /status"),
        Input("vehicle/event", "callback", note="mode changes the gateway made itself"),
    ),
    outputs=("control/mode", "cmd/pilot"),
    calls=("vehicle/request", "recorder/control", "tasking/control"),
    watches=("*",),   # every service's health, for GET /status and the modes' preconditions
)
