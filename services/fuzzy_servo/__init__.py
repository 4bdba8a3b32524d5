"""Fuzzy servo: the learning interval type-2 fuzzy visual servo of paper 002, section IV.

Kept import-light (no numpy work, no zenoh): the launcher and ``trepang --help`` import it.
"""

from shared.registry import ServiceSpec

SERVICE = ServiceSpec(
    name="fuzzy_servo",
    module="services.fuzzy_servo.service",
    description="IT2 fuzzy visual servo: detections + telemetry -> cmd/servo (autonomous capture)",
    order=60,
    cli="services.fuzzy_servo.cli:register",
)
