"""Sensor models (thesis Ch. 4.1, SCENARIO.md "Sensors"): direction sensors, star tracker, gyro, tachometer.

Direction sensors (``sun_fine``, ``sun_coarse``, ``nadir``, ``mag``) measure ``normalise(v + N(0, σ² I₃))``
with ``v`` the true unit vector in body (Eq 4.1 with the noise in the tangent plane, renormalised: 2 dof).
Validity (an invalid measurement is a flag and a NaN vector, never a zero vector):

* sun sensors: sunlit, the (possibly reflected) ray inside the field of view, and arriving from in front
  of the face the sensor sits on (the body blocks rays from behind that face);
* nadir (IR earth) sensor: nadir inside its field of view and the sun *not* in it (the sun saturates an
  IR sensor, thesis §5.2.2);
* magnetometer: always.

Realism (``DirectionSensorConfig`` fields, fixed per run, all off in the thesis preset). With ``v`` the true
vector (the magnetometer: the Earth field plus the spacecraft's residual field ``B_res`` at the sensor, in T),
``R = R(θ_mis)`` the active rotation of the misalignment rotation vector (Rodrigues) and ``b`` the bias::

    s = R v                          the sensor frame is turned by θ_mis: FOV checks use s, the face check v
    x = s/|s| + b + σ n              bias and noise on the unit vector (n ~ N(0, I₃), pre-drawn)
    magnetometer with saturation L:  x ← clip(|s| x, −L, L) per axis  (tesla), then quantised over ±L
    otherwise:                       x ← x/|x|, then quantised over ±1
    measured = x/|x|

Quantisation with ``n`` bits over ±L rounds each axis to the nearest multiple of the LSB ``2L/2ⁿ`` (mid-tread,
clipped to ±L), so it moves each axis by at most LSB/2 before the final normalisation. With everything off the
formula is the thesis's ``normalise(v/|v| + σ n)`` to the last bit.

The star tracker measures ``q_bi`` with a rotation-vector noise of σ per axis; valid when its boresight is
more than ``sun_exclusion_deg`` from the sun (or in eclipse) and more than ``earth_exclusion_deg`` from the
earth limb. The gyro measures ``ω_bi + b + n`` with a random-walk bias; the tachometer each wheel's momentum.

All noise is drawn before the run, once per sensor from its own child of the scenario's seed sequence, so
switching one sensor on or off does not change another sensor's noise.

Earth albedo on the coarse sun sensor (``environment.albedo``, off in the thesis preset). The coarse sensor is a
head of K cosine photodiodes (``sensors.coarse_sun_head``: normals ``n_i`` tilted from the boresight, matrix
``N`` with rows ``n_i``) whose direction is the least-squares solve ``N⁺ I`` of the diode currents. Its response
to the (possibly reflected) sun is the direction model above; the albedo adds the currents
``ΔI_i = E_alb,i / E_sun`` (:func:`testbed.environment.albedo.albedo_step`: the sunlit visible cap seen through
each diode's cosine response, cells behind the mounting face blocked), so the sensor sees::

    v = s + N⁺ ΔI          (then misalignment, bias, noise as above)

exact for the linear head when every diode is sunlit, first order otherwise (:func:`albedo_offset`).

Coil coupling (``actuators.magnetorquers.field_at_magnetometer``, off in the thesis preset): the magnetometer
sample at step ``k`` is taken before the step's command, so it sees the coils' dipole ``m`` of step ``k − 1``
through ``B_coil = K m`` (:func:`testbed.magnetic_dipole.coil_coupling_matrix`), added to the Earth field and
``B_res``; with ``controller.mag_blanking`` the sample falls in the coils' off-window and carries none.

The per-step formulas are numba kernels (:func:`direction_measurement`, :func:`sees`, :func:`albedo_offset`),
used by both simulator paths (:mod:`testbed.truth_loop`) and by :class:`DirectionSensor`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from testbed.attitude import quat_mul, quat_to_dcm, rotvec_to_quat
from testbed.environment.albedo import albedo_step
from testbed.scenario import DirectionSensorConfig, PhotodiodeHeadConfig, SensorsConfig

__all__ = ["SENSOR_STREAMS", "DirectionSensor", "SensorNoise", "albedo_offset", "coarse_diode_estimate",
           "direction_measurement",
           "mount_face_normal", "photodiode_head", "quantise", "rotation_matrix", "sees", "star_tracker_measurement",
           "star_tracker_valid"]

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


def rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Active rotation matrix ``R`` (3, 3) of a rotation vector ``θ = Φ e`` (rad): ``R v`` turns ``v`` by Φ about e.

    ``R = A(q(θ))ᵀ`` with the thesis attitude matrix (Eq 3.10, passive) of :func:`testbed.attitude.rotvec_to_quat`.
    """
    return np.ascontiguousarray(quat_to_dcm(rotvec_to_quat(np.asarray(rotvec, dtype=float))).T)


def photodiode_head(boresight_b: np.ndarray, head: PhotodiodeHeadConfig) -> tuple[np.ndarray, np.ndarray]:
    """Diode normals of a coarse sun sensor head (``sensors.coarse_sun_head``) and its linear solve.

    Ring normals ``n_i = cos t b + sin t (cos φ_i u + sin φ_i w)``, ``φ_i = 2π i / K`` (``K = head.n_diodes``,
    ``t = head.tilt_deg``), with ``b`` the unit boresight, ``u`` perpendicular to it (from the body axis least
    aligned with ``b``) and ``w = b × u``; with ``head.boresight_diode`` the first row is ``b`` itself.

    Returns
    -------
    normals : ndarray (K or K + 1, 3)
        Unit diode normals, body frame.
    solve : ndarray (3, K or K + 1)
        ``N⁺`` (Moore–Penrose): the head's direction from its diode currents when every diode is lit
        (``N⁺ N = I₃``).
    """
    b = np.asarray(boresight_b, dtype=float)
    b = b / np.linalg.norm(b)
    h = np.eye(3)[int(np.argmin(np.abs(b)))]
    u = np.cross(b, h)
    u /= np.linalg.norm(u)
    w = np.cross(b, u)
    t = math.radians(head.tilt_deg)
    phi = 2.0 * np.pi * np.arange(head.n_diodes) / head.n_diodes
    normals = math.cos(t) * b + math.sin(t) * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w)
    if head.boresight_diode:
        normals = np.vstack([b, normals])
    return np.ascontiguousarray(normals), np.ascontiguousarray(np.linalg.pinv(normals))


def coarse_diode_estimate(normals_b: np.ndarray, directions_b: np.ndarray, irradiance: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Cosine-photodiode currents and the head's least-squares sun direction over its lit diodes.

    The currents of several sources add through each diode's clipped cosine response; the head solves
    ``x = (Σ_lit n nᵀ)⁺ Σ_lit I n`` over the diodes with ``I > 0`` (Basilisk's ``cssWlsEst`` with unit weights).
    With one source and ≥ 3 independent lit diodes it returns that source exactly; :func:`albedo_offset` is
    its linearisation for a small extra current with every diode lit (then ``x = s + N⁺ ΔI``).

    Parameters
    ----------
    normals_b : array_like of shape (K, 3)
        Unit diode normals, body frame (:func:`photodiode_head`).
    directions_b : array_like of shape (N, S, 3)
        Unit source directions, body frame.
    irradiance : array_like of shape (N, S)
        Source irradiances (≥ 0) in units of the direct solar irradiance.

    Returns
    -------
    estimate : ndarray of shape (N, 3)
        ``normalise(x)``, unit, body frame (NaN rows where no diode is lit).
    currents : ndarray of shape (N, K)
        ``I_k = Σ_s E_s max(0, n_k·d_s)`` (diode current per unit responsivity and area).
    """
    Nk = np.asarray(normals_b, dtype=np.float64)
    d = np.asarray(directions_b, dtype=np.float64)
    E = np.asarray(irradiance, dtype=np.float64)
    cosk = np.maximum(np.einsum("kj,nsj->nsk", Nk, d), 0.0)
    current = np.einsum("ns,nsk->nk", E, cosk)
    lit = current > 0.0
    A = np.einsum("nk,ki,kj->nij", lit.astype(np.float64), Nk, Nk)
    rhs = np.einsum("nk,kj->nj", current, Nk)
    x = np.einsum("nij,nj->ni", np.linalg.pinv(A), rhs)
    with np.errstate(invalid="ignore", divide="ignore"):
        est = x / np.linalg.norm(x, axis=1, keepdims=True)
    return est, current


@njit(cache=True)
def albedo_offset(nadir_b, sun_b, r_m, normals, solve, face, has_face, albedo, radius_m, n_rings, n_azimuth,
                  currents, out):
    """The albedo's change of a photodiode head's sensed direction, ``N⁺ ΔI`` (3,) into ``out`` (body frame).

    ``nadir_b``, ``sun_b`` true unit vectors in body; ``r_m`` the orbit radius (m); ``normals`` (K, 3) and
    ``solve`` (3, K) from :func:`photodiode_head`; ``face`` the mounting face's outward normal (body);
    ``currents`` (K,) receives ``ΔI_i = E_alb,i/E_sun`` (:func:`testbed.environment.albedo.albedo_step`).
    """
    zen = np.empty(3)
    for j in range(3):
        zen[j] = -nadir_b[j]
    albedo_step(r_m, zen, sun_b, normals, face, has_face, albedo, radius_m, n_rings, n_azimuth, currents)
    for j in range(3):
        acc = 0.0
        for i in range(currents.shape[0]):
            acc += solve[j, i] * currents[i]
        out[j] = acc


@njit(cache=True)
def quantise(x, full_scale, bits):
    """Round each axis of ``x`` (3,) in place to the nearest multiple of ``2 full_scale / 2**bits``, clipped to
    ±``full_scale`` (mid-tread ADC); ``bits = 0`` leaves ``x`` unchanged."""
    if bits <= 0:
        return
    lsb = 2.0 * full_scale / 2.0**bits
    for j in range(3):
        v = lsb * np.rint(x[j] / lsb)
        x[j] = min(max(v, -full_scale), full_scale)


@njit(cache=True)
def sees(v, R, boresight, cos_fov, fov_limited, face, has_face):
    """Field-of-view check of a direction sensor for the true direction ``v`` (3,) in body.

    The boresight cone is checked on the sensed direction ``R v`` (the misaligned sensor frame), the mounting
    face on ``v`` itself (the body blocks rays from behind the face the sensor sits on).
    """
    if fov_limited:
        c = 0.0
        for i in range(3):
            c += (R[i, 0] * v[0] + R[i, 1] * v[1] + R[i, 2] * v[2]) * boresight[i]
        if c <= cos_fov:
            return False
    if has_face and v[0] * face[0] + v[1] * face[1] + v[2] * face[2] <= 0.0:
        return False
    return True


@njit(cache=True)
def direction_measurement(v, R, bias, sigma, noise, bits, saturation, out):
    """The measured unit vector of a direction sensor (module docstring), written to ``out`` (3,).

    Parameters
    ----------
    v : ndarray (3,)
        True vector in body, any length (the magnetometer: field plus residual field, T).
    R : ndarray (3, 3)
        Misalignment rotation (identity when aligned).
    bias, noise : ndarray (3,)
        Bias (unit-vector units) and the step's standard-normal draw.
    sigma : float
        Noise standard deviation (unit-vector units).
    bits : int
        Quantisation bits per axis (0 = off).
    saturation : float
        Per-axis limit in the units of ``v`` (magnetometer, T); 0 = none.

    Returns
    -------
    bool
        False when the result has no direction (zero vector): the measurement is invalid.
    """
    s0 = R[0, 0] * v[0] + R[0, 1] * v[1] + R[0, 2] * v[2]
    s1 = R[1, 0] * v[0] + R[1, 1] * v[1] + R[1, 2] * v[2]
    s2 = R[2, 0] * v[0] + R[2, 1] * v[1] + R[2, 2] * v[2]
    n = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    if not n > 0.0:
        return False
    out[0] = s0 / n + bias[0] + sigma * noise[0]
    out[1] = s1 / n + bias[1] + sigma * noise[1]
    out[2] = s2 / n + bias[2] + sigma * noise[2]
    if saturation > 0.0:
        for j in range(3):
            out[j] = min(max(n * out[j], -saturation), saturation)
        quantise(out, saturation, bits)
    elif bits > 0:
        m = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
        for j in range(3):
            out[j] /= m
        quantise(out, 1.0, bits)
    m = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    if not m > 0.0:
        return False
    for j in range(3):
        out[j] /= m
    return True


@dataclass
class DirectionSensor:
    """A unit-vector sensor: noise σ, boresight and field of view, the face it is mounted on, its realism.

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
        c = self.config
        b = np.asarray(c.boresight_b, dtype=float)
        self.boresight_b = b / np.linalg.norm(b)
        self.cos_fov = math.cos(math.radians(c.fov_half_deg))
        self.fov_limited = c.fov_half_deg < 180.0
        self.sigma = c.sigma
        self.R = rotation_matrix(c.misalignment_rad) if any(c.misalignment_rad) else np.eye(3)
        self.bias = np.asarray(c.bias, dtype=float)
        self.residual_field_b_T = np.asarray(c.residual_field_b_T, dtype=float)
        self.face = np.zeros(3) if self.face_normal_b is None else np.asarray(self.face_normal_b, dtype=float)

    def in_fov(self, v_b: np.ndarray) -> bool:
        """Is the unit direction ``v_b`` inside the field of view (and in front of the mounting face)?"""
        return bool(sees(np.asarray(v_b, dtype=float), self.R, self.boresight_b, self.cos_fov, self.fov_limited,
                         self.face, self.face_normal_b is not None))

    def noisy(self, v_b: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """The measured unit vector for a true vector ``v_b`` (any length) and a standard-normal draw (3,)."""
        out = np.empty(3)
        if not direction_measurement(np.asarray(v_b, dtype=float), self.R, self.bias, self.sigma,
                                     np.asarray(noise, dtype=float), self.config.quantisation_bits,
                                     self.config.saturation, out):
            out[:] = np.nan
        return out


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

    Attributes
    ----------
    direction_stacked : ndarray (4, N, 3)
        Standard-normal draws of the direction sensors in the order of ``DIRECTION_CONFIG``
        (:data:`testbed.interfaces.DIRECTION_SENSORS`); ``direction`` maps each name to its (N, 3) view.
    star, gyro_white, gyro_bias : ndarray (N, 3)
        Star-tracker rotation noise (rad), gyro white noise and bias (rad/s). ``tacho`` (N, n_wheels): N·m·s.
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

        # the direction sensors' draws go into one (4, N, 3) array, the loop's input, without a stacked copy
        # (issue 16, memory); ``direction`` holds views of it by name
        self.direction_stacked = np.zeros((len(DIRECTION_CONFIG), n_steps, 3))
        for i, (n, cfg) in enumerate(DIRECTION_CONFIG.items()):
            if not getattr(config, cfg).noise_free:  # the same draws as ``draw``, written in place
                gen(n).standard_normal((n_steps, 3), out=self.direction_stacked[i])
        self.direction = {n: self.direction_stacked[i] for i, n in enumerate(DIRECTION_CONFIG)}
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
    """Measured ``q_bi``: the truth rotated by a small body-frame noise rotation vector (rad), shape (..., 4)."""
    return quat_mul(rotvec_to_quat(noise_rotvec), q_bi)


def star_tracker_valid(boresight_b: np.ndarray, sun_b: np.ndarray, nadir_b: np.ndarray, eclipse: np.ndarray,
                       earth_angular_radius_rad: np.ndarray, sun_exclusion_deg: float, earth_exclusion_deg: float
                       ) -> np.ndarray:
    """Star-tracker validity (bool, shape (...)): boresight clear of the sun (or eclipse) and of the earth limb.

    ``sun_b``, ``nadir_b`` unit vectors (..., 3) in body; angles by the atan2 form of
    :func:`testbed.vec3.angle_between`.
    """
    def angle(v: np.ndarray) -> np.ndarray:
        c = np.cross(boresight_b, v)
        return np.arctan2(np.sqrt(np.sum(c * c, axis=-1)), v @ boresight_b)

    sun_ok = np.asarray(eclipse, dtype=bool) | (angle(sun_b) > math.radians(sun_exclusion_deg))
    earth_ok = angle(nadir_b) > np.asarray(earth_angular_radius_rad) + math.radians(earth_exclusion_deg)
    return sun_ok & earth_ok
