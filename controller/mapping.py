"""Head rotation (rotation vector) -> neck joint targets (pan, tilt, roll), with safety limits.

The neck is a serial chain: pan turns about the base's vertical axis, tilt about the lateral
axis carried by pan, roll about the frontal axis carried by tilt. In the head frame of
docs/design.md (x lateral = pitch, y vertical = yaw, z frontal = roll) the chain's orientation is

    R = R_y(pan) @ R_x(tilt) @ R_z(roll),

which is scipy's *intrinsic* Euler sequence "YXZ" (upper case = rotations about the moving
axes), so ``Rotation.from_rotvec(r).as_euler("YXZ")`` returns exactly (pan, tilt, roll) and
``Rotation.from_euler("YXZ", [pan, tilt, roll])`` is the forward kinematics. Decomposing
instead of reading rx/ry/rz as joint angles matters once two axes move together: a nod during
a turn is not a pure tilt in joint space.

Per joint, in this order:

1. ``angle = gain * euler_angle + offset_rad + neutral_rad`` (gain may be negative to flip a
   direction; ``neutral_rad`` from the robot profile is the rest pose, so zero motion maps to
   neutral + offset);
2. plus the idle motion (below);
3. clipped to the joint's ``[min_rad, max_rad]`` from the profile;
4. a rate limiter: speed <= min(mapping.max_velocity_rad_s, joint max_velocity_rad_s),
   acceleration <= mapping.max_acceleration_rad_s2, and never faster towards a joint limit
   than it can brake before reaching it. Motion inside the limits passes unchanged,
   bit for bit. When a target jumps, the output accelerates towards it and brakes in time
   (the catch-up speed is capped so that it can still stop within the remaining distance),
   so a step is reached without ringing (overshoot below 1 mrad at the default limits).

Idle motion: a slow, small sway of the three joints (two incommensurate sinusoids each,
peak <= ``idle.amplitude_rad``, base period ``idle.period_s``). It fades in over
``IDLE_FADE_IN_S`` once no speech has been seen for ``idle.silence_s``, and fades out over
``IDLE_FADE_OUT_S`` as soon as speech resumes, driven by a per-frame speaking flag (the
pipeline derives it from the MFCC frame energy). The sway's phase is the frame index, so
streaming and offline agree exactly.

The mapper is a streaming stage with no look-ahead (``latency_frames = 0``) and an offline
twin; its state (position, velocity, silence counter) carries across pushes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from headsync.controller.config import MappingConfig
from headsync.core.joints import JOINT_ORDER
from headsync.core.profile import RobotProfile
from headsync.core.rates import FRAME_RATE_HZ

EULER_SEQUENCE = "YXZ"  # intrinsic: pan (y), then tilt (x'), then roll (z'')
IDLE_FADE_IN_S = 1.5   # idle sway eases in slowly: a sudden start would look like a twitch
IDLE_FADE_OUT_S = 0.3  # and gets out of the way quickly when speech-driven motion returns
# Pushes of at most this many frames (the live low-latency hops) run the idle envelope frame
# by frame in Python floats: at that size cheaper than its vectorised form's numpy calls,
# and the same recursion, float for float.
PER_FRAME_MAX_FRAMES = 8
# Idle sway per joint: (relative amplitude, period as a multiple of period_s, phase) of two
# sinusoids. Incommensurate periods (golden ratio) keep the pattern from visibly repeating;
# relative amplitudes of each joint sum to <= 1, so the peak stays within amplitude_rad.
_IDLE_TERMS = {
    "pan": ((0.6, 1.0, 0.0), (0.4, 1.618, 1.3)),
    "tilt": ((0.5, 0.77, 2.1), (0.3, 1.31, 0.4)),
    "roll": ((0.35, 1.17, 4.0), (0.25, 0.63, 2.7)),
}


def brake_speed(distance: float, a_dt: float, inv_a_dt2: float) -> float:
    """The highest speed from which whole 10 ms steps of deceleration stop within ``distance``.

    Moving at ``m * a*dt`` and then slowing by ``a*dt`` per step covers
    ``a*dt^2 * (K + 1) * (m - K/2)`` with ``K = floor(m)`` (the current step included); this
    inverts that, so a state on the curve stays on it step after step and stops exactly at
    ``distance`` with no step decelerating by more than ``a*dt``.

    Args:
        distance: remaining distance (rad), >= 0.
        a_dt: acceleration limit times the step (rad/s per step).
        inv_a_dt2: 1 / (a * dt^2).
    """
    u = max(0.0, distance) * inv_a_dt2
    k = math.floor((math.sqrt(1.0 + 8.0 * u) - 1.0) / 2.0)  # largest K with K(K+1)/2 <= u
    if (k + 1) * (k + 2) / 2.0 <= u:
        k += 1
    elif k * (k + 1) / 2.0 > u:
        k -= 1
    return a_dt * min(u / (k + 1) + k / 2.0, k + 1.0)


def rotvec_to_joints(rotvec: np.ndarray) -> np.ndarray:
    """Decompose rotation vectors (n, 3) into the chain's (pan, tilt, roll) angles (n, 3)."""
    r = np.asarray(rotvec, dtype=float).reshape(-1, 3)
    if len(r) == 0:
        return np.empty((0, 3))
    # numpy, not scipy's Rotation: importing scipy.spatial costs about 0.3 s of every
    # `headsync predict`/`run` start. Same result as Rotation.from_rotvec(r).as_euler("YXZ")
    # to float rounding (tests/unit/test_mapping.py compares them). Unit quaternion first, with
    # the series of sin(t/2)/t near zero as scipy uses:
    # (Written out for few numpy calls: the mapper runs this on every pipeline push.)
    x, y, z = r.T
    theta = np.sqrt(x * x + y * y + z * z)  # np.linalg.norm(r, axis=1), same floats
    half = 0.5 * theta
    small = theta < 1e-3
    if small.any():
        t2 = theta * theta
        # sin(t/2) / t with the zeros divided by 1: no division warning to silence
        scale = np.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0,
                         np.sin(half) / np.where(small, 1.0, theta))
    else:
        scale = np.sin(half) / theta
    x, y, z = x * scale, y * scale, z * scale
    w = np.cos(half)
    xx = x * x
    # Entries of R = R_y(pan) R_x(tilt) R_z(roll) that the decomposition reads:
    # R02 = sin(pan) cos(tilt), R22 = cos(pan) cos(tilt), R12 = -sin(tilt),
    # R10 = cos(tilt) sin(roll), R11 = cos(tilt) cos(roll).
    r02 = 2.0 * (x * z + w * y)
    r22 = 1.0 - 2.0 * (xx + y * y)
    r12 = 2.0 * (y * z - w * x)
    r10 = 2.0 * (x * y + w * z)
    r11 = 1.0 - 2.0 * (xx + z * z)
    cos_tilt = np.hypot(r10, r11)
    joints = np.empty((len(r), 3))
    pan, tilt, roll = joints.T
    np.arctan2(r02, r22, out=pan)
    np.arctan2(-r12, cos_tilt, out=tilt)
    tilt += 0.0  # no -0.0 at rest (it prints as "-0")
    np.arctan2(r10, r11, out=roll)
    # Gimbal lock (tilt at +-90 deg, far outside any neck's range): like scipy, roll = 0 and
    # the whole turn about the vertical goes to pan (R00 = cos(pan), R20 = -sin(pan)).
    lock = cos_tilt < 1e-9
    if lock.any():
        r00 = 1.0 - 2.0 * (y * y + z * z)
        r20 = 2.0 * (x * z - w * y)
        pan[lock] = np.arctan2(-r20, r00)[lock]
        roll[lock] = 0.0
    return joints


def joints_to_rotvec(joints: np.ndarray) -> np.ndarray:
    """Forward kinematics of the chain: (pan, tilt, roll) angles (n, 3) -> rotation vectors."""
    j = np.asarray(joints, dtype=float).reshape(-1, 3)
    if len(j) == 0:
        return np.empty((0, 3))
    # Not on the real-time path (sim analysis, tests): scipy's import cost is paid only here.
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler(EULER_SEQUENCE, j).as_rotvec()


class HeadMapper:
    """Rotation vectors (n, 3) -> joint targets (n, 3) in the order pan, tilt, roll (radians).

    Args:
        mapping: gains, offsets, rate limits and idle settings.
        profile: the robot's joints (limits, neutral pose, per-joint speed limit).
        rate_hz: frame rate of the input (100 Hz).
    """

    latency_frames = 0

    def __init__(self, mapping: MappingConfig, profile: RobotProfile,
                 rate_hz: float = FRAME_RATE_HZ) -> None:
        self.mapping = mapping
        self.profile = profile
        self.dt = 1.0 / rate_hz
        joints = [profile.joint(name) for name in JOINT_ORDER]
        per_joint = [getattr(mapping, name) for name in JOINT_ORDER]
        self.gain = np.array([m.gain for m in per_joint])
        self.base = np.array([m.offset_rad + j.neutral_rad for m, j in
                              zip(per_joint, joints, strict=True)])
        self.lo = np.array([j.min_rad for j in joints])
        self.hi = np.array([j.max_rad for j in joints])
        self.v_max = np.array([min(mapping.max_velocity_rad_s, j.max_velocity_rad_s)
                               for j in joints])
        self.a_max = float(mapping.max_acceleration_rad_s2)
        self._a_dt = self.a_max * self.dt
        self._joint_limits = [(float(v), float(lo), float(hi)) for v, lo, hi in
                              zip(self.v_max, self.lo, self.hi, strict=True)]
        # Columns (3, 1) for the limiter's tests over joints x frames.
        self._v_max_col, self._lo_col, self._hi_col = (a[:, None] for a in
                                                       (self.v_max, self.lo, self.hi))
        # The largest v (v / 2a + dt) of the limiter's "near a joint limit" test for a speed
        # within v_max: a joint farther than this from its limits cannot trigger it.
        self._near_limit_room = self._v_max_col * (self._v_max_col * (0.5 / self.a_max)
                                                   + self.dt)
        self.neutral_pose = np.clip(self.base, self.lo, self.hi)
        idle = mapping.idle
        self.idle_enabled = bool(idle.enabled and idle.amplitude_rad > 0)
        self._silence_frames = round(idle.silence_s * rate_hz)
        self._fade_in_step = self.dt / IDLE_FADE_IN_S
        self._fade_out_step = self.dt / IDLE_FADE_OUT_S
        # (3, terms) amplitude, angular frequency per frame and phase of the idle sinusoids.
        self._idle_amp = np.array([[a * idle.amplitude_rad for a, _, _ in _IDLE_TERMS[n]]
                                   for n in JOINT_ORDER])
        self._idle_omega = np.array([[2 * math.pi * self.dt / (p * idle.period_s)
                                      for _, p, _ in _IDLE_TERMS[n]] for n in JOINT_ORDER])
        self._idle_phase = np.array([[ph for _, _, ph in _IDLE_TERMS[n]] for n in JOINT_ORDER])
        self.reset()

    def reset(self, pose: Sequence[float] | np.ndarray | None = None) -> None:
        """Start a new stream at rest in ``pose`` (default: the neutral pose)."""
        start = self.neutral_pose if pose is None else np.clip(
            np.asarray(pose, dtype=float), self.lo, self.hi)
        self._y = [float(v) for v in start]        # last output per joint
        self._v = [0.0, 0.0, 0.0]                  # last output velocity
        self._x_prev = list(self._y)               # last (clipped) target
        self._frame = 0                            # frames seen: the idle sway's clock
        self._silent = 0                           # consecutive frames without speech
        self._fade = 0.0                           # idle envelope before easing, 0..1
        self.last_idle = np.empty((0, 3))          # idle offsets added by the last push

    # --- pieces ----------------------------------------------------------------------------

    def targets(self, rotvec: np.ndarray) -> np.ndarray:
        """Joint angles after gain, offset and neutral pose, before idle and limits."""
        return rotvec_to_joints(rotvec) * self.gain + self.base

    def _idle(self, n: int, speaking: np.ndarray) -> np.ndarray:
        """Idle offsets (n, 3) for the next n frames; advances the silence state."""
        if not self.idle_enabled:
            return np.zeros((n, 3))
        if self._fade == 0.0 and speaking.all():
            # Speech with the sway faded out, as in most pushes: what the envelope gives.
            self._silent = 0
            return np.zeros((n, 3))
        env = self._envelope(speaking)
        if not env.any():
            # Faded out, as while speaking: zeros, as when idle is off, instead of the sway
            # times 0 (signed zeros, which leave every target as +0.0 does: only a target
            # of -0.0 could tell, and that takes an offset and a neutral pose of -0.0).
            return np.zeros((n, 3))
        env = env * env * (3.0 - 2.0 * env)  # smoothstep: no kink at the start or the end
        t = (self._frame + np.arange(n))[:, None, None]
        sway = (self._idle_amp * np.sin(self._idle_omega * t + self._idle_phase)).sum(axis=2)
        return sway * env[:, None]

    def _envelope(self, speaking: np.ndarray) -> np.ndarray:
        """The idle envelope before easing (n,), 0..1; advances the silence state.

        Per frame: speech resets the silence count and fades out by ``_fade_out_step``; a
        silent frame counts, and fades in by ``_fade_in_step`` once ``_silence_frames`` have
        passed (out before), clamped to [0, 1]. Evaluated run by run of one direction with a
        sequential sum (``np.add.accumulate`` adds in order, as the per-frame recursion does)
        and the clamp after it, so the values are the recursion's bit for bit: a clamped sum
        of steps of one sign stays clamped.
        """
        n = len(speaking)
        if n <= PER_FRAME_MAX_FRAMES:
            return self._envelope_per_frame(speaking)
        count = np.arange(1, n + 1)
        # Silent frames counted at each frame: since the last speech frame, or continuing the
        # count carried from the previous push when no speech came yet.
        last_speech = np.maximum.accumulate(np.where(speaking, count, 0))
        silent = np.where(last_speech > 0, count - last_speech, self._silent + count)
        rising = ~speaking & (silent >= self._silence_frames)
        env = np.empty(n)
        fade = self._fade
        edges = (np.flatnonzero(rising[1:] != rising[:-1]) + 1).tolist()
        for start, stop in zip([0, *edges], [*edges, n], strict=True):
            if rising[start]:
                steps = np.full(stop - start + 1, self._fade_in_step)
                steps[0] = fade
                env[start:stop] = np.minimum(np.add.accumulate(steps)[1:], 1.0)
            elif fade == 0.0:
                env[start:stop] = 0.0  # the common case while speaking: nothing to fade
            else:
                steps = np.full(stop - start + 1, -self._fade_out_step)
                steps[0] = fade
                env[start:stop] = np.maximum(np.add.accumulate(steps)[1:], 0.0)
            fade = float(env[stop - 1])
        self._silent, self._fade = int(silent[-1]), fade
        return env

    def _envelope_per_frame(self, speaking: np.ndarray) -> np.ndarray:
        """:meth:`_envelope` as its per-frame recursion, in Python floats (short pushes)."""
        silent, fade = self._silent, self._fade
        env = []
        for flag in speaking.tolist():
            if flag:
                silent = 0
                fade = max(0.0, fade - self._fade_out_step)
            else:
                silent += 1
                fade = (min(1.0, fade + self._fade_in_step) if silent >= self._silence_frames
                        else max(0.0, fade - self._fade_out_step))
            env.append(fade)
        self._silent, self._fade = silent, fade
        return np.array(env)

    # Tests set this False to run the per-frame limiter on every frame (the reference).
    _vectorised = True

    def _limit(self, x: np.ndarray) -> np.ndarray:
        """The rate limiter over targets x (n, 3) already inside the joint limits.

        The limiter is a recursion, but a frame within every limit passes its target through
        unchanged, and which frames those are follows from the targets alone as long as the
        output has been on its targets for the two frames before (its position and speed
        are then the targets'). So that test runs on all frames and joints at once, and only
        the frames from a limit hit until the output is back on its targets go through the
        per-frame recursion (:meth:`_recurse`): the same floats as running it on every frame.
        """
        # Joints as rows: per-joint reductions and lists run along contiguous memory.
        xt = x.T.copy()  # (a C-ordered copy: the outputs are written into it)
        dt = self.dt
        prev = np.empty_like(xt)
        prev[:, 0] = self._y
        prev[:, 1:] = xt[:, :-1]
        v_cmd = (xt - prev) / dt  # each frame's speed if every frame before it passed
        if self._vectorised:
            v_prev = np.empty_like(xt)
            v_prev[:, 0] = self._v
            v_prev[:, 1:] = v_cmd[:, :-1]
            # The recursion's tests of a frame whose state is (prev, v_prev, no lag), written
            # as "passes" so that a NaN target counts as a hit and takes the recursion's path.
            ok = v_cmd <= v_prev + self._a_dt
            ok &= v_cmd >= v_prev - self._a_dt
            ok &= np.abs(v_cmd) <= self._v_max_col
            if self._x_prev != self._y:  # a lagging output: the catch-up logic applies
                ok[:, 0] &= np.array(self._x_prev) == np.array(self._y)
            # The recursion's cheap "near a joint limit" test must not fire either. It cannot
            # where the room to the limit exceeds its bound at the top speed (rounding is
            # monotonic), so the full test runs only for a joint that came that close. (A
            # NaN counts as close: its frames are hits already, the others get tested.)
            far = (self._hi_col - prev.max(axis=1, keepdims=True) >= self._near_limit_room) & \
                (prev.min(axis=1, keepdims=True) - self._lo_col >= self._near_limit_room)
            for j in np.flatnonzero(~far).tolist():
                vj, pj = v_cmd[j], prev[j]
                # v (v / 2a + dt) towards hi when moving up, towards lo (|v| = -v exactly)
                # when moving down: the recursion's expressions, float for float.
                av = np.abs(vj)
                reach = av * (av * (0.5 / self.a_max) + dt)
                gap = np.where(vj > 0.0, self.hi[j] - pj, pj - self.lo[j])
                ok[j] &= ~((vj != 0.0) & (gap < reach))
            hit = ~ok
        else:
            hit = np.ones(xt.shape, bool)
        hit_joints = hit.any(axis=1).tolist()
        if not any(hit_joints):  # every frame of every joint passed: the last frame's state
            self._y, self._x_prev = xt[:, -1].tolist(), xt[:, -1].tolist()
            self._v = v_cmd[:, -1].tolist()
            return x.copy()
        for j in range(3):
            if hit_joints[j]:  # the outputs replace the targets where they differ
                self._recurse(j, xt[j], v_cmd[j].tolist(), np.flatnonzero(hit[j]).tolist())
            else:  # every frame passed: the output is the targets
                self._y[j] = self._x_prev[j] = float(xt[j, -1])
                self._v[j] = float(v_cmd[j, -1])
        return np.ascontiguousarray(xt.T)

    def _recurse(self, j: int, row: np.ndarray, speeds: list[float], hits: list[int]) -> None:
        """Joint ``j``'s outputs: the per-frame recursion from each hit until back on target.

        Args:
            j: the joint.
            row: its targets (n,), overwritten with its outputs.
            speeds: ``(targets[t] - targets[t - 1]) / dt`` (the first from the last output).
            hits: the frames that may not pass, ascending; every other frame passes if the
                output is on its targets at the frame before it.
        """
        targets = row.tolist()
        y, v, xp = self._y[j], self._v[j], self._x_prev[j]
        vmax, lo, hi = self._joint_limits[j]
        dt, a_dt = self.dt, self._a_dt
        inv_a_dt2 = 1.0 / (self.a_max * dt * dt)
        half_inv_a = 0.5 / self.a_max
        resume = self._vectorised
        brake, copysign = brake_speed, math.copysign
        n = len(targets)
        t = 0  # next frame to compute
        for h in hits:
            if h < t:
                continue  # already computed by the recursion below
            if h > t:  # frames t .. h-1 passed: the state is the last one's target
                y = xp = targets[h - 1]
                v = speeds[h - 1]
            t = h
            while t < n:
                xt = targets[t]
                lag = xp - y
                v_cmd = (xt - y) / dt
                if lag != 0.0:
                    # Catch up with a lagging output no faster than it can brake again, so
                    # a step ends without overshoot or ringing.
                    cap = brake(abs(lag), a_dt, inv_a_dt2)
                    catch = lag / dt
                    if abs(catch) > cap:
                        v_cmd = (xt - xp) / dt + copysign(cap, lag)
                v_new = v_cmd
                if v_new > v + a_dt:
                    v_new = v + a_dt
                elif v_new < v - a_dt:
                    v_new = v - a_dt
                if v_new > vmax:
                    v_new = vmax
                elif v_new < -vmax:
                    v_new = -vmax
                # Never approach a joint limit faster than it can brake before it, so the
                # limit is met without an infinite deceleration. (Cheap test first: the
                # stopping distance is below v^2 / 2a + |v| dt.)
                if v_new > 0.0 and hi - y < v_new * (v_new * half_inv_a + dt):
                    v_new = min(v_new, brake(hi - y, a_dt, inv_a_dt2))
                elif v_new < 0.0 and y - lo < -v_new * (-v_new * half_inv_a + dt):
                    v_new = max(v_new, -brake(y - lo, a_dt, inv_a_dt2))
                if v_new == v_cmd and (xt - y) / dt == v_cmd:
                    y_new = xt  # inside every limit: pass the target through exactly
                else:
                    y_new = min(hi, max(lo, y + v_new * dt))
                    v_new = (y_new - y) / dt
                row[t] = y_new
                y, v, xp = y_new, v_new, xt
                t += 1
                if resume and y == xt and v == speeds[t - 1]:
                    break  # back on its targets: the vectorised test holds again from t
        if t < n:  # the frames after the last hit passed
            y = xp = targets[-1]
            v = speeds[-1]
        self._y[j], self._v[j], self._x_prev[j] = y, v, xp

    # --- stage interface -------------------------------------------------------------------

    def push(self, chunk: np.ndarray, speaking: np.ndarray | None = None) -> np.ndarray:
        """Map rotation vectors (n, 3) to joint targets (n, 3).

        Args:
            chunk: rotation vectors, one row per 10 ms frame.
            speaking: per-frame speech flag (n,); ``None`` = speaking (no idle motion).

        Returns:
            (n, 3) joint targets pan, tilt, roll in radians.
        """
        rotvec = np.asarray(chunk, dtype=float)
        if rotvec.ndim != 2 or rotvec.shape[1] != 3:
            raise ValueError(f"mapper input must have shape (n, 3), got {rotvec.shape}")
        n = len(rotvec)
        if n == 0:
            self.last_idle = np.empty((0, 3))
            return np.empty((0, 3))
        flags = np.ones(n, bool) if speaking is None else np.asarray(speaking, bool)
        if flags.shape != (n,):
            raise ValueError(f"speaking flags must have shape ({n},), got {flags.shape}")
        idle = self._idle(n, flags)
        self.last_idle = idle
        self._frame += n
        with np.errstate(invalid="ignore"):  # a NaN frame is held below, not warned about
            x = self._hold_non_finite(self.targets(rotvec) + idle)
        return self._limit(np.clip(x, self.lo, self.hi))

    def _hold_non_finite(self, x: np.ndarray) -> np.ndarray:
        """A NaN or infinite target (a broken model's frame) repeats the joint's last good
        target (the last output before the chunk), so the head holds still, never jumps."""
        bad = ~np.isfinite(x)
        if not bad.any():
            return x
        frames = np.arange(len(x))
        for j in np.flatnonzero(bad.any(axis=0)).tolist():
            last_good = np.maximum.accumulate(np.where(bad[:, j], -1, frames))
            x[:, j] = np.where(last_good >= 0, x[np.maximum(last_good, 0), j], self._y[j])
        return x

    def flush(self) -> np.ndarray:
        """Nothing is held back (no look-ahead); reset for a new stream."""
        self.reset()
        return np.empty((0, 3))

    def offline(self, rotvec: np.ndarray, speaking: np.ndarray | None = None) -> np.ndarray:
        """The offline twin: map a whole array from the neutral pose, leaving state alone."""
        twin = HeadMapper(self.mapping, self.profile, 1.0 / self.dt)
        return twin.push(rotvec, speaking)


__all__ = ["EULER_SEQUENCE", "HeadMapper", "brake_speed", "joints_to_rotvec", "rotvec_to_joints"]
