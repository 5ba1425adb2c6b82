"""Sensor models (thesis Ch. 4.1, SCENARIO.md "Sensors"): direction sensors, star tracker, gyro, tachometer.

Direction sensors (``sun_fine``, ``sun_coarse``, ``nadir``, ``mag``) measure ``normalise(v + N(0, σ² I₃))``
with ``v`` the true unit vector in body (Eq 4.1 with the noise in the tangent plane, renormalised: 2 dof).
Validity (an invalid measurement is a flag and a NaN vector, never a zero vector):

* sun sensors: sunlit, the (possibly reflected) ray inside the field of view, and arriving from in front
  of the face the sensor sits on (the body blocks rays from behind that face);
* nadir (IR earth) sensor: nadir inside its field of view and the sun *not* in it (the sun saturates an
  IR sensor, thesis §5.2.2);
* magnetometer: always.

The star tracker measures ``q_bi`` with a rotation-vector noise of σ per axis; valid when its boresight is
more than ``sun_exclusion_deg`` from the sun (or in eclipse) and more than ``earth_exclusion_deg`` from the
earth limb. The gyro measures ``ω_bi + b + n`` with a random-walk bias; the tachometer each wheel's momentum.

All noise is drawn before the run, once per sensor from its own child of the scenario's seed sequence, so
switching one sensor on or off does not change another sensor's noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from testbed.attitude import quat_mul, rotvec_to_quat
from testbed.scenario import DirectionSensorConfig, SensorsConfig
from testbed.vec3 import dot, norm

__all__ = ["SENSOR_STREAMS", "DirectionSensor", "SensorNoise", "mount_face_normal"]

# fixed child indices of the scenario seed sequence (stable across sensor selections)
SENSOR_STREAMS = {"sun_fine": 0, "sun_coarse": 1, "nadir": 2, "mag": 3, "star": 4, "gyro": 5, "tacho": 6,
                  "gyro_bias": 7}
# direction sensor name -> its field of SensorsConfig
DIRECTION_CONFIG = {"sun_fine": "fine_sun", "sun_coarse": "coarse_sun", "nadir": "nadir", "mag": "magnetometer"}


def mount_face_normal(position_m: tuple[float, float, float], body_size_m: tuple[float, float, float]
                      ) -> np.ndarray:
    """Outward normal of the body face a sensor sits on (the face its position is closest to), shape (3,)."""
    p = np.asarray(position_m, dtype=float)
    half = np.asarray(body_size_m, dtype=float) / 2.0
    axis = int(np.argmin(half - np.abs(p)))
    n = np.zeros(3)
    n[axis] = 1.0 if p[axis] >= 0.0 else -1.0
    return n


@dataclass
class DirectionSensor:
    """A unit-vector sensor: noise σ, boresight and field of view, the face it is mounted on.

    Parameters
    ----------
    name : str
    config : DirectionSensorConfig
    face_normal_b : ndarray (3,) or None
        Outward normal of the mounting face; rays must arrive from its front (``None``: no face check).
    """

    name: str
    config: DirectionSensorConfig
    face_normal_b: np.ndarray | None = None

    def __post_init__(self) -> None:
        b = np.asarray(self.config.boresight_b, dtype=float)
        self.boresight_b = b / np.linalg.norm(b)
        self.cos_fov = math.cos(math.radians(self.config.fov_half_deg))
        self.sigma = self.config.sigma

    def in_fov(self, v_b: np.ndarray) -> bool:
        """Is the unit direction ``v_b`` inside the field of view (and in front of the mounting face)?"""
        if self.config.fov_half_deg < 180.0 and dot(v_b, self.boresight_b) <= self.cos_fov:
            return False
        return not (self.face_normal_b is not None and dot(v_b, self.face_normal_b) <= 0.0)

    def noisy(self, v_b: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """``normalise(v/|v| + σ n)``: the measured unit vector for a true vector ``v_b`` (any length)."""
        u = v_b / norm(v_b)
        m = u + self.sigma * noise
        return m / norm(m)


class SensorNoise:
    """Pre-drawn noise for every sensor of a run (N steps), from the scenario's seed.

    A sensor whose config says ``noise_free`` gets zero noise (gyro: no white noise and no bias); its σ is
    still what the estimators are told.

    Parameters
    ----------
    config : SensorsConfig
    n_steps : int
    n_wheels : int
    seed_sequence : numpy.random.SeedSequence
        The run's sensor seed sequence; children are taken at the fixed indices of ``SENSOR_STREAMS``.
    dt_s : float
    """

    def __init__(self, config: SensorsConfig, n_steps: int, n_wheels: int,
                 seed_sequence: np.random.SeedSequence, dt_s: float) -> None:
        children = seed_sequence.spawn(len(SENSOR_STREAMS))

        def gen(name: str) -> np.random.Generator:
            return np.random.default_rng(children[SENSOR_STREAMS[name]])

        def draw(name: str, noise_free: bool) -> np.ndarray:
            # a noise-free sensor (config ``noise_free``) gets zeros; its stream is simply not used, so the
            # other sensors' noise does not change
            return np.zeros((n_steps, 3)) if noise_free else gen(name).standard_normal((n_steps, 3))

        self.direction = {n: draw(n, getattr(config, cfg).noise_free) for n, cfg in DIRECTION_CONFIG.items()}
        self.star = draw("star", config.star_tracker.noise_free) * config.star_tracker.sigma
        g = config.gyro
        self.gyro_white = draw("gyro", g.noise_free) * g.sigma_rad_s
        if g.noise_free:
            self.gyro_bias = np.zeros((n_steps, 3))
        else:
            rb = gen("gyro_bias")
            b0 = rb.uniform(-g.initial_bias_max_rad_s, g.initial_bias_max_rad_s, 3)
            walk = rb.standard_normal((n_steps, 3)) * g.bias_walk_rad_s_sqrt_s * math.sqrt(dt_s)
            walk[0] = 0.0
            self.gyro_bias = b0 + np.cumsum(walk, axis=0)
        self.tacho = gen("tacho").standard_normal((n_steps, n_wheels)) * config.tachometer_sigma_Nms


def star_tracker_measurement(q_bi: np.ndarray, noise_rotvec: np.ndarray) -> np.ndarray:
    """Measured ``q_bi``: the truth rotated by a small body-frame noise rotation vector (rad), shape (4,)."""
    return quat_mul(rotvec_to_quat(noise_rotvec), q_bi)
