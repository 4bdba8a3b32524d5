"""Control plane: FastAPI REST + WebSocket API for modes, arming, pilot input, health, auth."""

from shared.registry import ServiceSpec

SERVICE = ServiceSpec(
    name="control_plane",
    module="services.control_plane.service",
    description="FastAPI control plane on 127.0.0.1:8000 (/api/v1, /docs, operator console at /)",
    order=90,
)
