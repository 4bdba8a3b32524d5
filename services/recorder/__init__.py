"""Recorder: every bus topic to MCAP (Foxglove-ready), replay onto the bus, export to training datasets."""

from shared.registry import ServiceSpec

SERVICE = ServiceSpec(
    name="recorder",
    module="services.recorder.service",
    description="MCAP recorder (start/stop from the control plane or `trepang record`), replay, dataset export",
    order=80,
    cli="services.recorder.cli:register",
)
