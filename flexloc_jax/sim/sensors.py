"""Synthetic GDTM radar (TI IWR1443 range-Doppler) and microphone array (ReSpeaker, 4 raw mics).

Part of the simulator (`flexloc_jax.sim.simulate`); pure numpy. Geometry and axes are those of
`sim_scene` (world metres, y up; node-local +z forward, +y up, +x left; all sensors at the node position).

Radar (`RadarModel.frame`): a (256, 16) float32 map of raw TI heatmap units (integers, about 4353 +- 705
overall, as GDTM's own normaliser assumes). The car appears at
  range bin   = |car - T| / RADAR_RANGE_RES_M                      (bin b is range b * 0.04 m)
  Doppler bin = 8 + v_r / RADAR_DOPPLER_RES_MPS, wrapped into 0..15  (fftshifted: bin 8 is zero velocity;
                v_r = d|car - T|/dt, positive when the car moves away from the node)
with power ~ gain(azimuth, elevation) / range^4; the gain is flat to +-60 degrees azimuth and falls off
outside, and narrows in elevation. The static room (walls, floor, ceiling, ray cast from the node) returns
at zero Doppler; near-range leakage, a noise floor and speckle complete it. Values are log power mapped
affinely to raw units, as the TI demo's log-magnitude heatmap is.

Microphones (`MicArray`): 4 mics on a square of radius MIC_RADIUS_M in the node's local x-z plane, mic m
(column m + 1 of the ReSpeaker array) at local (r sin a_m, 0, r cos a_m) with a_m = 45 + 90 m degrees.
The car emits a motor tone whose fundamental follows its speed (MOTOR_BASE_HZ + MOTOR_HZ_PER_MPS * speed,
with harmonics) plus broadband noise; mic m hears it delayed by |car - mic_m| / 343 m/s (a fractional
delay, cubic interpolation) with 1/distance gain, plus independent room noise and a common mains hum.
The delay uses the car position at the reception time (the car moves < 2 cm during the ~15 ms of flight).
"""
from __future__ import annotations

import math

import numpy as np

from flexloc_jax.sim import scene as sim_scene

# ------------------------------------------------------------------------------------------- radar
RADAR_RANGE_BINS = 256
RADAR_DOPPLER_BINS = 16
RADAR_RANGE_RES_M = 0.04       # Range bin width: 256 bins cover 10.24 m.
RADAR_DOPPLER_RES_MPS = 0.18   # Doppler bin width: +-1.44 m/s unambiguous (the car drives <= 1.2 m/s).
RADAR_RATE_HZ = 4.0            # Frame rate of the TI demo in GDTM; frames are held between updates.
RADAR_AZ_FLAT_DEG = 60.0       # Azimuth gain is flat inside +-60 degrees ...
RADAR_AZ_ROLLOFF_DEG = 12.0    # ... and falls as a Gaussian of this width outside.
RADAR_EL_SIGMA_DEG = 28.0      # Elevation gain: a Gaussian of this width.
RADAR_RAW_MEAN = 4353.0        # GDTM's own normaliser constants for range_doppler.
RADAR_RAW_STD = 705.0
# Affine map from log power (dB) to raw units, calibrated so a typical synthetic frame has the mean and
# std above (checked in tests/test_simulate.py).
_RADAR_DB_REF = 1.8
_RADAR_RAW_PER_DB = 168.0
_CAR_POWER = 3.0e4             # Car return at 1 m on boresight, relative to the noise floor (linear).
_CLUTTER_POWER = 60.0          # Room return scale (linear, per unit of the gain-weighted ray sum).
_SPECKLE_LOOKS = 6             # Non-coherent sum over virtual antennas: Gamma(6) / 6 power fluctuation.


def radar_gain(azimuth, elevation):
  """Two-way antenna power gain (...) for local azimuth/elevation in radians."""
  az = np.degrees(np.abs(azimuth))
  el = np.degrees(elevation)
  g_az = np.exp(-0.5 * (np.maximum(az - RADAR_AZ_FLAT_DEG, 0.0) / RADAR_AZ_ROLLOFF_DEG) ** 2)
  g_az = g_az * (1.0 - 0.25 * (np.minimum(az, RADAR_AZ_FLAT_DEG) / RADAR_AZ_FLAT_DEG) ** 2)
  return g_az * np.exp(-0.5 * (el / RADAR_EL_SIGMA_DEG) ** 2)


def local_angles(local):
  """(azimuth, elevation) radians of local points/directions (..., 3); azimuth positive to the left (+x)."""
  x, y, z = local[..., 0], local[..., 1], local[..., 2]
  return np.arctan2(x, z), np.arctan2(y, np.hypot(x, z))


def room_clutter_profile(pose: sim_scene.NodePose) -> np.ndarray:
  """Zero-Doppler room return (256,) linear power: the static room ray cast over the radar's field of view."""
  az = np.radians(np.linspace(-90, 90, 91))
  el = np.radians(np.linspace(-70, 70, 71))
  aa, ee = np.meshgrid(az, el)
  local = np.stack([np.sin(aa) * np.cos(ee), np.sin(ee), np.cos(aa) * np.cos(ee)], axis=-1)
  world = pose.to_world_dirs(local)
  t, surface = sim_scene.cast_room(pose.position, world)  # unit directions: t is the range
  normal_axis = np.where((surface == sim_scene.FLOOR) | (surface == sim_scene.CEILING), 1,
                         np.where((surface == sim_scene.WALL_NEG_X) | (surface == sim_scene.WALL_POS_X), 0, 2))
  cos_inc = np.abs(np.take_along_axis(world, normal_axis[..., None], axis=-1)[..., 0])
  # Extended surfaces: power per solid-angle cell ~ gain * reflectivity * incidence / r^2 (beam-filling).
  w = radar_gain(aa, ee) * np.cos(ee) * cos_inc ** 2 / np.maximum(t, 0.3) ** 2
  w = w * np.where(surface == sim_scene.FLOOR, 0.35, 1.0)  # Mats and concrete scatter less than walls.
  b = t / RADAR_RANGE_RES_M
  i = np.floor(b).astype(np.int64)
  f = b - i
  prof = np.zeros(RADAR_RANGE_BINS + 1)
  ok = i < RADAR_RANGE_BINS
  np.add.at(prof, i[ok], (w * (1 - f))[ok])
  np.add.at(prof, i[ok] + 1, (w * f)[ok])
  prof = prof[:RADAR_RANGE_BINS]
  # The range window spreads every return over a few bins.
  kernel = np.exp(-0.5 * (np.arange(-4, 5) / 1.2) ** 2)
  return np.convolve(prof, kernel / kernel.sum(), mode="same") * _CLUTTER_POWER


class RadarModel:
  """Range-Doppler frames of one node: the room clutter is computed once, the car added per frame."""

  def __init__(self, pose: sim_scene.NodePose):
    self.pose = pose
    bins = np.arange(RADAR_RANGE_BINS)
    # Noise floor with near-range leakage (TX->RX coupling shows in the first bins of every TI heatmap).
    floor = 1.0 + 40.0 * np.exp(-bins / 3.0) + 2.0 * np.exp(-bins / 40.0)
    clutter = room_clutter_profile(pose)
    doppler_leak = np.full(RADAR_DOPPLER_BINS, 0.004)
    doppler_leak[7] = doppler_leak[9] = 0.05
    doppler_leak[8] = 1.0
    self.static_power = (floor[:, None] + clutter[:, None] * doppler_leak[None, :]).astype(np.float64)

  @staticmethod
  def car_bins(pose: sim_scene.NodePose, car_position, car_velocity):
    """Continuous (range bin, Doppler bin, range m, radial velocity m/s, azimuth, elevation) of the car."""
    rel = np.asarray(car_position, np.float64) - pose.position
    rng_m = float(np.linalg.norm(rel))
    v_r = float(np.dot(np.asarray(car_velocity, np.float64), rel) / max(rng_m, 1e-6))
    az, el = local_angles(pose.to_local(car_position))
    return (rng_m / RADAR_RANGE_RES_M, RADAR_DOPPLER_BINS // 2 + v_r / RADAR_DOPPLER_RES_MPS, rng_m, v_r,
            float(az), float(el))

  def power(self, car_position, car_velocity, static: bool = True) -> np.ndarray:
    """Expected linear power (256, 16): the room (if `static`) plus the car at this position/velocity."""
    rb, db, rng_m, _, az, el = self.car_bins(self.pose, car_position, car_velocity)
    p_car = _CAR_POWER * float(radar_gain(az, el)) / max(rng_m, 0.3) ** 4
    r = np.arange(RADAR_RANGE_BINS) - rb
    d = (np.arange(RADAR_DOPPLER_BINS) - db + RADAR_DOPPLER_BINS / 2) % RADAR_DOPPLER_BINS - RADAR_DOPPLER_BINS / 2
    # The car spans ~0.3 m (several range bins) and its wheels spread the Doppler a little.
    car = p_car * np.exp(-0.5 * (r / 1.6) ** 2)[:, None] * np.exp(-0.5 * (d / 0.55) ** 2)[None, :]
    return (self.static_power + car) if static else car

  def frame(self, car_position, car_velocity, rng: np.random.Generator | None = None) -> np.ndarray:
    """One (256, 16) float32 range-Doppler frame in raw units; speckle from `rng` (None: expected value)."""
    p = self.power(car_position, car_velocity)
    if rng is not None:
      p = p * rng.gamma(_SPECKLE_LOOKS, 1.0 / _SPECKLE_LOOKS, p.shape)
    raw = RADAR_RAW_MEAN + _RADAR_RAW_PER_DB * (10.0 * np.log10(p) - _RADAR_DB_REF)
    return np.rint(raw).astype(np.float32)  # The TI demo sends integers.


# -------------------------------------------------------------------------------------------- audio
AUDIO_RATE_HZ = 16000
SPEED_OF_SOUND_MPS = 343.0
MIC_RADIUS_M = 0.032
MIC_ANGLES_DEG = (45.0, 135.0, 225.0, 315.0)
MOTOR_BASE_HZ = 110.0         # Motor tone fundamental at rest ...
MOTOR_HZ_PER_MPS = 260.0      # ... rising with speed (about 370 Hz at 1 m/s).
_MOTOR_HARMONICS = ((1, 1.0, 0.0), (2, 0.55, 0.7), (3, 0.3, 1.9), (5, 0.12, 0.4))  # (h, amplitude, phase)
_TONE_AMPLITUDE = (0.04, 0.10)   # Tone amplitude at 1 m: a + b * speed.
_NOISE_AMPLITUDE = (0.01, 0.05)  # Broadband motor/wheel noise RMS at 1 m: a + b * speed.
_ROOM_NOISE_RMS = 0.0025         # Independent per-mic noise (electronics, diffuse room).
_HUM_AMPLITUDE = 0.002           # Mains hum (50 Hz + 100 Hz), the same at every mic.
_SOURCE_PAD_S = 0.5              # Source signal starts this long before the view (flight time < 50 ms).


def mic_positions_local() -> np.ndarray:
  """(4, 3) local positions of the raw microphones (ReSpeaker columns 1..4), metres."""
  a = np.radians(MIC_ANGLES_DEG)
  return np.stack([MIC_RADIUS_M * np.sin(a), np.zeros(4), MIC_RADIUS_M * np.cos(a)], axis=-1)


def _band_noise(rng: np.random.Generator, n: int, lo_hz: float, hi_hz: float) -> np.ndarray:
  """Unit-RMS noise of length n, band-limited to [lo, hi] Hz with a gentle 1/sqrt(f) tilt (FFT shaping)."""
  n_fft = 1 << max(int(n - 1).bit_length(), 4)  # A power of two: pocketfft is slow on large prime factors.
  spec = np.fft.rfft(rng.standard_normal(n_fft))
  f = np.fft.rfftfreq(n_fft, 1.0 / AUDIO_RATE_HZ)
  shape = ((f >= lo_hz) & (f <= hi_hz)) / np.sqrt(np.maximum(f, lo_hz) / lo_hz)
  x = np.fft.irfft(spec * shape, n_fft)[:n]
  return x / max(float(np.sqrt(np.mean(x * x))), 1e-12)


class CarSound:
  """The car's emitted sound on the 16 kHz grid of one view, from its speed over time.

  times_s/speed_mps: the motion's time grid (seconds from the view start) and speed there; duration_s:
  how long the view lasts. `source` holds samples at times (n / 16000 - _SOURCE_PAD_S).
  """

  def __init__(self, times_s, speed_mps, duration_s: float, rng: np.random.Generator):
    n = int(math.ceil((duration_s + _SOURCE_PAD_S) * AUDIO_RATE_HZ)) + 8
    t = np.arange(n) / AUDIO_RATE_HZ - _SOURCE_PAD_S
    speed = np.interp(t, times_s, speed_mps).astype(np.float32)
    f0 = MOTOR_BASE_HZ + MOTOR_HZ_PER_MPS * speed.astype(np.float64)
    phase = 2 * np.pi * np.cumsum(f0) / AUDIO_RATE_HZ + rng.uniform(0, 2 * np.pi)
    phase = np.mod(phase, 2 * np.pi).astype(np.float32)  # float64 sum (long views), float32 from here on
    s1, c1 = np.sin(phase), np.cos(phase)
    tone = np.zeros(n, np.float32)
    sh, ch, h_prev = s1, c1, 1
    for h, amp, ph in _MOTOR_HARMONICS:
      while h_prev < h:  # sin/cos of h*phase by the angle-addition recurrence (two transcendentals in all).
        sh, ch = sh * c1 + ch * s1, ch * c1 - sh * s1
        h_prev += 1
      tone += np.float32(amp * math.cos(ph)) * sh + np.float32(amp * math.sin(ph)) * ch
    tone *= (_TONE_AMPLITUDE[0] + _TONE_AMPLITUDE[1] * speed) / np.float32(1.2)
    noise = _band_noise(rng, n, 150.0, 5000.0).astype(np.float32)
    noise *= _NOISE_AMPLITUDE[0] + _NOISE_AMPLITUDE[1] * speed
    self.source = (tone + noise).astype(np.float32)

  @classmethod
  def from_source(cls, source: np.ndarray) -> "CarSound":
    """A CarSound around already computed `source` samples (a cached copy of another's `.source`)."""
    sound = cls.__new__(cls)
    sound.source = np.asarray(source, np.float32)
    return sound

  def at(self, times_s) -> np.ndarray:
    """The emitted signal at arbitrary (fractional) times, by Catmull-Rom cubic interpolation."""
    idx = (np.asarray(times_s, np.float64) + _SOURCE_PAD_S) * AUDIO_RATE_HZ
    return cubic_interp(self.source, idx)


def cubic_interp(x: np.ndarray, idx) -> np.ndarray:
  """Catmull-Rom interpolation of samples x at fractional indices idx (clamped to the valid range)."""
  idx = np.clip(idx, 1.0, len(x) - 3.0)
  i = np.floor(idx).astype(np.int64)
  mu = (idx - i).astype(np.float32)
  x0, x1, x2, x3 = x[i - 1], x[i], x[i + 1], x[i + 2]
  return x1 + 0.5 * mu * (x2 - x0 + mu * (2 * x0 - 5 * x1 + 4 * x2 - x3 + mu * (3 * (x1 - x2) + x3 - x0)))


class MicArray:
  """The 4 raw microphones of one node: reception of a `CarSound` plus room noise, block by block."""

  def __init__(self, pose: sim_scene.NodePose, rng: np.random.Generator):
    self.pose = pose
    self.mics_world = pose.position + pose.to_world_dirs(mic_positions_local())  # (4, 3)
    self.rng = rng
    self._hum_phase = rng.uniform(0, 2 * np.pi, 2)

  def receive(self, sound: CarSound, t0_s: float, n: int, car_xyz) -> np.ndarray:
    """(n, 4) float32 mic signals for reception times t0_s + k / 16000, k < n.

    car_xyz: (n, 3) car (sound source) positions at those times. Quantised to int16 / 32767 like GDTM's
    pydub chunks and clipped to [-1, 1].
    """
    t = t0_s + np.arange(n) / AUDIO_RATE_HZ
    # Source-sample index of the reception times (float64: long views need the precision), then minus the
    # flight time per mic; the geometry itself is float32 (0.1 mm is far below a sample, 21 mm).
    base = (t + _SOURCE_PAD_S) * AUDIO_RATE_HZ
    car = np.asarray(car_xyz, np.float32)
    out = np.empty((n, 4), np.float32)
    for m in range(4):
      mx, my, mz = (np.float32(c) for c in self.mics_world[m])
      dist = np.sqrt((car[:, 0] - mx) ** 2 + (car[:, 1] - my) ** 2 + (car[:, 2] - mz) ** 2)
      out[:, m] = cubic_interp(sound.source, base - dist * np.float32(AUDIO_RATE_HZ / SPEED_OF_SOUND_MPS))
      out[:, m] /= np.maximum(dist, np.float32(0.2))
    out += (_ROOM_NOISE_RMS * self.rng.standard_normal((n, 4))).astype(np.float32)
    hum = _HUM_AMPLITUDE * (np.sin(2 * np.pi * 50 * t + self._hum_phase[0])
                            + 0.5 * np.sin(2 * np.pi * 100 * t + self._hum_phase[1]))
    out += hum[:, None].astype(np.float32)
    return (np.rint(np.clip(out, -1.0, 1.0) * 32767.0) / 32767.0).astype(np.float32)


def respeaker_chunk(mics: np.ndarray) -> np.ndarray:
  """(n, 6) float32 ReSpeaker array: column 0 the processed channel (mean of the mics), 1..4 the raw mics,
  5 the (silent) playback channel."""
  n = mics.shape[0]
  out = np.zeros((n, 6), np.float32)
  out[:, 1:5] = mics
  out[:, 0] = np.rint(mics.mean(axis=1) * 32767.0) / 32767.0
  return out


def doa_degrees(pose: sim_scene.NodePose, car_position) -> int:
  """ReSpeaker-style direction of arrival: the car's azimuth in the mic plane, integer degrees in [0, 360)."""
  local = pose.to_local(car_position)
  return int(round(math.degrees(math.atan2(local[0], local[2])))) % 360
