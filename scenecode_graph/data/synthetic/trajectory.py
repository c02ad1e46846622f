"""Smooth random camera walks inside a room, looking at furniture mostly.

The eye follows a Catmull-Rom spline through random free-space waypoints (clearance >= 0.6 m,
height 1.2-1.8 m), sampled by arc length with a smoothly varying speed; the look-at point follows
a second spline through the room's interest points (furniture centres, weighted by size). The
consecutive-frame motion is calibrated per sequence to SceneNet RGB-D's statistics (paper
Table 1: rotation mean 5.95 deg, translation mean 0.149 m), scaled by the baseline option: the
translation by rescaling the arc-length steps, the rotation by bisection on the look-at point's
speed (or, where the eye's motion alone turns the view too fast, on how lazily the heading
follows the target). Turns are capped at 3x the mean rotation per frame. The
whole eye path keeps >= ``MIN_CLEARANCE`` from every surface, so every depth exceeds ~0.3 m.
"""
from __future__ import annotations

from typing import List

import gtsam
import numpy as np

from ...errors import DataError
from .scene import Room

TRANS_MEAN = 0.149        # metres per frame (paper Table 1)
ROT_MEAN_DEG = 5.95       # degrees per frame (paper Table 1)
BASELINES = {"small": 0.4, "default": 1.0, "large": 2.0}
MIN_CLEARANCE = 0.45      # metres from the eye to any surface (z >= 0.45 cos(36 deg) > 0.3)
WAYPOINT_CLEARANCE = 0.6
UP = np.array([0.0, 0.0, 1.0])


def _catmull_rom(points: np.ndarray, per_segment: int = 48) -> np.ndarray:
    """Dense samples of the uniform Catmull-Rom spline through ``points`` (K x 3)."""
    P = np.concatenate([points[:1], points, points[-1:]])
    t = np.linspace(0, 1, per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(P) - 2):
        p0, p1, p2, p3 = P[i - 1], P[i], P[i + 1], P[i + 2]
        out.append(0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2 +
                          (3 * p1 - p0 - 3 * p2 + p3) * t ** 3))
    out.append(points[-1:])
    return np.concatenate(out)


def _arc_sample(dense: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s`` along the polyline ``dense``."""
    cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    return np.stack([np.interp(s, cum, dense[:, j]) for j in range(3)], 1), cum[-1]


def _smooth_noise(rng, n: int, sigma: float) -> np.ndarray:
    """Unit-variance Gaussian-filtered white noise of length n."""
    pad = int(4 * sigma) + 1
    w = rng.standard_normal(n + 2 * pad)
    k = np.exp(-0.5 * (np.arange(-pad, pad + 1) / sigma) ** 2)
    x = np.convolve(w, k / k.sum(), mode="valid")[:n]
    return (x - x.mean()) / (x.std() + 1e-12) if n > 1 else np.zeros(n)


def _eye_waypoints(room: Room, rng, length: float) -> np.ndarray:
    W, L, H = room.size
    zmax = min(1.8, H - 0.7)

    def sample(n):
        return np.stack([rng.uniform(0, W, n), rng.uniform(0, L, n),
                         rng.uniform(1.2, zmax, n)], 1)

    for _ in range(50):
        cand = sample(200)
        cand = cand[room.clearance(cand) >= WAYPOINT_CLEARANCE]
        if len(cand):
            break
    else:
        raise DataError(f"synthetic room seed={room.seed} has no free space for a camera")
    pts = [cand[0]]
    total = 0.0
    while total < length:
        cand = sample(100)
        d = np.linalg.norm(cand - pts[-1], axis=1)
        cand, d = cand[(d > 0.6) & (d < 1.8)], d[(d > 0.6) & (d < 1.8)]
        ok = room.clearance(cand) >= WAYPOINT_CLEARANCE
        # the chord must stay clear too (the spline stays close to it)
        seg = pts[-1][None, None] + np.linspace(0, 1, 8)[None, :, None] * (cand - pts[-1])[:, None]
        if len(cand):
            ok &= room.clearance(seg.reshape(-1, 3)).reshape(len(cand), 8).min(1) >= 0.5
        if not ok.any():
            if len(pts) > 1:      # dead end: step back
                total -= np.linalg.norm(pts[-1] - pts[-2])
                pts.pop()
            continue
        i = int(np.flatnonzero(ok)[0])
        pts.append(cand[i])
        total += d[i]
    return np.array(pts)


def _look_rotations(eye: np.ndarray, target: np.ndarray, max_turn_deg: float,
                    gain: float = 1.0) -> np.ndarray:
    """(n, 3, 3) camera-to-world rotations looking from eye towards target (z forward, y down).

    Heading and pitch follow the target's direction with ``gain`` (1 = at once) and turn at
    most ``max_turn_deg`` per frame, so a target passing close to the camera never flips the
    view; the pitch stays within [-55, 25] deg (no looking straight down, no degenerate look-at).
    """
    g = target - eye
    want = np.arctan2(g[:, 1], g[:, 0])
    cap = np.deg2rad(max_turn_deg)
    h = np.maximum(np.linalg.norm(g[:, :2], axis=1), 1.0)
    want_pitch = np.clip(np.arctan2(g[:, 2], h), np.deg2rad(-55), np.deg2rad(25))
    yaw, pitch = np.empty_like(want), np.empty_like(want)
    yaw[0], pitch[0] = want[0], want_pitch[0]
    for i in range(1, len(want)):
        turn = (want[i] - yaw[i - 1] + np.pi) % (2 * np.pi) - np.pi
        yaw[i] = yaw[i - 1] + np.clip(gain * turn, -cap, cap)
        pitch[i] = pitch[i - 1] + np.clip(gain * (want_pitch[i] - pitch[i - 1]), -cap, cap)
    z = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    x = np.cross(z, UP)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], 2)


def rotation_steps_deg(R: np.ndarray) -> np.ndarray:
    """Angles (deg) of the relative rotations between consecutive (n, 3, 3) rotations."""
    c = (np.einsum("nij,nij->n", R[:-1], R[1:]) - 1) / 2
    return np.rad2deg(np.arccos(np.clip(c, -1, 1)))


def make_trajectory(room: Room, num_frames: int, rng: np.random.Generator,
                    baseline: str = "default") -> List[gtsam.Pose3]:
    """``num_frames`` poses T_world_cam of a smooth walk through ``room``."""
    if baseline not in BASELINES:
        raise DataError(f"unknown baseline {baseline!r}; expected one of {sorted(BASELINES)}")
    if num_frames < 1:
        raise DataError(f"num_frames must be >= 1, got {num_frames}")
    scale = BASELINES[baseline]
    step, rot_target = TRANS_MEAN * scale, ROT_MEAN_DEG * scale
    n = num_frames
    # Eye: arc-length steps with a smoothly varying speed (SceneNet's std/mean is ~0.6).
    speed = np.clip(1 + 0.5 * _smooth_noise(rng, max(n - 1, 1), 3.0), 0.15, None)
    steps = step * speed / speed.mean()
    s = np.concatenate([[0], np.cumsum(steps)])[:n]
    best = None
    for _ in range(30):
        dense = _catmull_rom(_eye_waypoints(room, rng, s[-1] * 1.2 + 0.5))
        eye, length = _arc_sample(dense, s)
        if n > 1:  # chords are shorter than arcs: rescale so the frame-to-frame mean is exact
            chord = np.linalg.norm(np.diff(eye, axis=0), axis=1).mean()
            eye, length = _arc_sample(dense, s * step / chord)
            length /= step / chord
        if length >= s[-1] and room.clearance(dense).min() >= MIN_CLEARANCE:
            best = eye
            break
    if best is None:
        raise DataError(f"synthetic room seed={room.seed}: no collision-free camera path found")
    eye = best
    # Target: a spline through interest points, travelled at a speed calibrated on rotation.
    w = room.interest_weight / room.interest_weight.sum()
    idx = rng.choice(len(room.interest), size=max(4, n // 3 + 4), p=w)
    idx = idx[np.concatenate([[True], idx[1:] != idx[:-1]])]
    tpts = room.interest[idx] + rng.uniform(-0.2, 0.2, (len(idx), 3))
    tdense = _catmull_rom(tpts)
    tnoise = np.clip(1 + 0.5 * _smooth_noise(rng, max(n - 1, 1), 3.0), 0.1, None)
    tcum = np.concatenate([[0], np.cumsum(tnoise / tnoise.mean())])[:n]

    def rotations(k, gain=1.0):
        target, _ = _arc_sample(tdense, k * tcum)
        return _look_rotations(eye, target, 3 * rot_target, gain)

    def mean_rot(*args):
        return rotation_steps_deg(rotations(*args)).mean()

    def bisect(f, lo, hi):
        """Largest x in [lo, hi] with f(x) < rot_target (f increasing)."""
        for _ in range(25):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) < rot_target else (lo, mid)
        return lo

    if n < 2:
        R = rotations(0.0)
    elif mean_rot(0.0) < rot_target:
        # the target moves: calibrate its speed (metres per frame)
        R = rotations(bisect(mean_rot, 0.0, 2.0 * scale))
    else:
        # the eye's motion alone turns the view too fast (a close target): follow it lazily
        R = rotations(0.0, bisect(lambda gain: mean_rot(0.0, gain), 0.02, 1.0))
    return [gtsam.Pose3(gtsam.Rot3(R[i]), eye[i]) for i in range(n)]
