"""Sensors: pressure depth, IMU (gyro with bias, accelerometer), compass heading.

* **Pressure** — Blue Robotics' Bar30 measures absolute pressure; ArduSub reports it in
  SCALED_PRESSURE2 and derives depth = (p - p_surface) / (rho g). We add white noise
  (``depth_noise_m`` = 3 mm, 1 sigma) and quantise the depth to ``depth_resolution_m``
  = 0.5 cm (the resolution required of the sensor model; the Bar30 itself resolves 2 mm).
* **Gyro** — rate + bias + white noise; the bias follows a slow random walk
  (MPU-9250 class: 0.005 rad/s noise, 1e-4 rad/s/sqrt(s) bias walk).
* **Accelerometer** — specific force in the body frame (a - g), with 0.02 m/s^2 noise.
* **Heading** — true heading + 0.5 deg noise (a compensated magnetometer in the EKF).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.simulator.vehicle import GRAVITY, BlueROV2, cross

SURFACE_PRESSURE_PA = 101325.0


@dataclass
class SensorConfig:
    depth_noise_m: float = 0.003
    depth_resolution_m: float = 0.005
    gyro_noise: float = 0.005
    gyro_bias_walk: float = 1e-4
    gyro_bias_initial: float = 0.01
    accel_noise: float = 0.02
    heading_noise_deg: float = 0.5
    attitude_noise_rad: float = 0.002


@dataclass
class SensorReadings:
    depth_m: float = 0.0
    pressure_pa: float = SURFACE_PRESSURE_PA
    gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel: tuple[float, float, float] = (0.0, 0.0, -GRAVITY)
    heading_deg: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    climb_mps: float = 0.0       # up +, the autopilot's inertial-nav estimate
    temperature_c: float = 12.0


class Sensors:
    def __init__(self, config: SensorConfig, rng: np.random.Generator, water_density: float) -> None:
        self.config = config
        self.rng = rng
        self.rho = water_density
        self.gyro_bias = rng.standard_normal(3) * config.gyro_bias_initial
        self.readings = SensorReadings()

    def update(self, vehicle: BlueROV2, h: float) -> SensorReadings:
        c, rng = self.config, self.rng
        st = vehicle.state
        rot = vehicle.rotation()
        roll, pitch, yaw = vehicle.euler()
        depth_true = float(st.position[2])
        depth_noisy = depth_true + rng.standard_normal() * c.depth_noise_m
        depth = round(depth_noisy / c.depth_resolution_m) * c.depth_resolution_m
        pressure = SURFACE_PRESSURE_PA + self.rho * GRAVITY * max(depth, 0.0)
        self.gyro_bias += rng.standard_normal(3) * c.gyro_bias_walk * math.sqrt(h)
        gyro = st.velocity[3:] + self.gyro_bias + rng.standard_normal(3) * c.gyro_noise
        lin_acc = st.acceleration[:3] + cross(st.velocity[3:], st.velocity[:3])
        specific = lin_acc - rot.T @ np.array([0.0, 0.0, GRAVITY])
        accel = specific + rng.standard_normal(3) * c.accel_noise
        heading = (math.degrees(yaw) + rng.standard_normal() * c.heading_noise_deg) % 360.0
        vel_ned = rot @ st.velocity[:3]
        # ArduSub's inertial nav fuses baro and accelerometer into a climb rate; emulated as
        # the true vertical speed plus 1 cm/s noise.
        climb = -float(vel_ned[2]) + rng.standard_normal() * 0.01
        an = c.attitude_noise_rad
        self.readings = SensorReadings(
            depth_m=depth, pressure_pa=pressure, gyro=tuple(float(x) for x in gyro),
            accel=tuple(float(x) for x in accel), heading_deg=heading,
            roll=roll + rng.standard_normal() * an, pitch=pitch + rng.standard_normal() * an,
            yaw=math.radians(heading) if heading <= 180 else math.radians(heading - 360.0),
            climb_mps=climb,
        )
        return self.readings
