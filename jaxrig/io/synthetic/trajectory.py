"""Smooth rig trajectories through the synthetic scenes, continuous in time.

`world_from_body` evaluates a `RigTrajectory` at any times (so a desynchronised
camera or a motion-blur sub-frame is just another time). The body frame has OpenCV
axes (x right, y down, z forward, see `rigs`); the world is z up.

* street: driving along +x at ~5 m/s (1.3 m per frame at 4 fps) with a gentle
  lateral S-curve (two sinusoids, < 1 m), heading following the path plus a slow
  look-around wobble of a few degrees, small pitch/roll sway and 5 cm vertical bob.
* aerial: a drone at ~55 m altitude flying a gently curving line across the city at
  ~10 m/s, heading following the path, altitude bob of about 1 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrig.io.synthetic.geometry import Scene

__all__ = ["RigTrajectory", "trajectory", "world_from_body"]


@dataclass(frozen=True)
class RigTrajectory:
    """Analytic body trajectory.

    Attributes:
      kind: ``"street"`` or ``"aerial"``.
      fps: nominal frame rate; frame i is at time ``i / fps`` seconds.
      num_frames: number of frames.
      start: ``[3]`` position at t = 0 (world), before the lateral offsets.
      heading: base direction of travel, radians from world +x towards +y.
      speed: metres per second along the base direction.
      lateral: ``[2, 3]`` two sinusoids ``(amplitude m, period s, phase rad)``.
      bob: ``(amplitude m, period s, phase rad)`` vertical.
      wobble: ``[3, 3]`` yaw, pitch, roll sinusoids ``(amplitude rad, period s, phase)``.
    """

    kind: str
    fps: float
    num_frames: int
    start: np.ndarray
    heading: float
    speed: float
    lateral: np.ndarray
    bob: np.ndarray
    wobble: np.ndarray

    def frame_times(self) -> np.ndarray:
        """``[num_frames]`` nominal frame times in seconds."""
        return np.arange(self.num_frames) / self.fps


def _sines(params: np.ndarray, t: np.ndarray) -> np.ndarray:
    amp, period, phase = params[..., 0:1], params[..., 1:2], params[..., 2:3]
    return np.sum(amp * np.sin(2 * np.pi * t[None, :] / period + phase), axis=0)


def _position(traj: RigTrajectory, t: np.ndarray) -> np.ndarray:
    fwd = np.array([np.cos(traj.heading), np.sin(traj.heading), 0.0])
    left = np.array([-np.sin(traj.heading), np.cos(traj.heading), 0.0])
    lat = _sines(traj.lateral, t)
    up = _sines(traj.bob[None], t)
    return (traj.start[None, :] + (traj.speed * t)[:, None] * fwd[None, :]
            + lat[:, None] * left[None, :] + up[:, None] * np.array([0.0, 0.0, 1.0]))


def world_from_body(traj: RigTrajectory, times) -> np.ndarray:
    """Body poses ``[T, 4, 4]`` (float64) at ``times [T]`` seconds (any real values)."""
    t = np.atleast_1d(np.asarray(times, np.float64))
    pos = _position(traj, t)
    dt = 1e-3
    vel = (_position(traj, t + dt) - _position(traj, t - dt)) / (2 * dt)
    yaw = np.arctan2(vel[:, 1], vel[:, 0]) + _sines(traj.wobble[0:1], t)
    pitch = _sines(traj.wobble[1:2], t)
    roll = _sines(traj.wobble[2:3], t)
    out = np.tile(np.eye(4), (t.shape[0], 1, 1))
    # Level body at yaw 0: x right = world -y, y down = world -z, z forward = world +x.
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for i in range(t.shape[0]):
        cz, sz = np.cos(yaw[i]), np.sin(yaw[i])
        r_yaw = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        cp, sp = np.cos(pitch[i]), np.sin(pitch[i])
        r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])  # about body x
        cr, sr = np.cos(roll[i]), np.sin(roll[i])
        r_roll = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])  # about body z
        out[i, :3, :3] = r_yaw @ level @ r_pitch @ r_roll
        out[i, :3, 3] = pos[i]
    return out


def trajectory(scene: Scene, num_frames: int, fps: float = 4.0, seed: int = 0) -> RigTrajectory:
    """A smooth trajectory of ``num_frames`` frames at ``fps`` through ``scene``.

    The speed drops below the nominal one if the sequence would otherwise leave the
    scene (street: x in ``scene.layout["x_range"]``; aerial: the city extent).
    """
    if int(num_frames) <= 0:
        raise ValueError(f"num_frames must be positive, got {num_frames}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    rng = np.random.default_rng([seed, 11])
    duration = max(num_frames - 1, 1) / fps
    if scene.name == "street":
        x0, x1 = scene.layout["x_range"]
        start_x = x0 + rng.uniform(0.0, 8.0)
        speed = min(5.2 * rng.uniform(0.95, 1.05), (x1 - start_x) / duration)
        return RigTrajectory(
            kind="street",
            fps=float(fps),
            num_frames=int(num_frames),
            start=np.array([start_x, rng.uniform(-0.3, 0.3), scene.layout["eye_height"]]),
            heading=0.0,
            speed=float(speed),
            lateral=np.array([[rng.uniform(0.3, 0.6), rng.uniform(12, 20), rng.uniform(0, 6.3)],
                              [rng.uniform(0.1, 0.2), rng.uniform(4, 7), rng.uniform(0, 6.3)]]),
            bob=np.array([0.05, rng.uniform(2.2, 3.2), rng.uniform(0, 6.3)]),
            wobble=np.array([[np.deg2rad(4.0), rng.uniform(6, 9), rng.uniform(0, 6.3)],
                             [np.deg2rad(1.5), rng.uniform(3, 5), rng.uniform(0, 6.3)],
                             [np.deg2rad(1.0), rng.uniform(4, 6), rng.uniform(0, 6.3)]]),
        )
    if scene.name == "aerial":
        half = scene.layout["half_extent"]
        heading = rng.uniform(-0.4, 0.4)
        speed = min(10.0 * rng.uniform(0.95, 1.05), 1.6 * half / duration)
        back = 0.5 * speed * duration
        start = np.array([-back * np.cos(heading), -back * np.sin(heading), 0.0])
        start += np.array([0.0, rng.uniform(-15, 15), scene.layout["altitude"]])
        return RigTrajectory(
            kind="aerial",
            fps=float(fps),
            num_frames=int(num_frames),
            start=start,
            heading=float(heading),
            speed=float(speed),
            lateral=np.array([[rng.uniform(5, 10), rng.uniform(25, 40), rng.uniform(0, 6.3)],
                              [rng.uniform(0.5, 1.5), rng.uniform(6, 10), rng.uniform(0, 6.3)]]),
            bob=np.array([1.0, rng.uniform(8, 12), rng.uniform(0, 6.3)]),
            wobble=np.array([[np.deg2rad(3.0), rng.uniform(8, 12), rng.uniform(0, 6.3)],
                             [np.deg2rad(2.0), rng.uniform(5, 7), rng.uniform(0, 6.3)],
                             [np.deg2rad(2.0), rng.uniform(5, 7), rng.uniform(0, 6.3)]]),
        )
    raise ValueError(f"no trajectory for scene {scene.name!r}")
