"""The control loop compiled: a mission's plain control ticks and their physics steps in one
numba call into Bullet's C API (issue 30; docs/physics.md, "The tick compiled").

:meth:`MissionSim.run_until_decision` hands the loop to :class:`CompiledLoop` wherever it can:
the compiled loop runs control tick after control tick, each with its physics steps, for as
long as every robot's tick is *plain*, and stops before the first tick that is not, which the
mission's Python makes as before. A plain tick is one in which nothing happens but driving,
waiting, inspecting and counting:

- every robot's pose and wheel states read (one state request a robot), its localisation
  error advanced and its wheels' noise drawn from the blocks its streams drew;
- distance, dose (the trapezoid rule over the sources), drive and idle energy and the battery
  counted as :meth:`MissionSim._control_tick` counts them;
- a travelling robot follows its path by pure pursuit (:class:`PurePursuit`'s arithmetic),
  keeps its progress to the target and its stall clock, and the traffic rules find nobody near
  it (outside the dock; leaving the dock it waits for a robot of lower index ahead of it);
- a robot arriving at a patrol point begins its inspection (the inspection's time drawn from
  its stream ahead, ``MissionRobot.next_dwell_factor``, the same draw the Python makes);
- an idle, inspecting or failed robot holds still, its wheels' velocity motors at 0 while they
  turn, and an inspection counts down;
- then the period's rolling-resistance torques and physics steps, as :meth:`PlantSim.step`.

A robot that stands still is braked (``PlantSim.hold``'s calls, :func:`bullet.brake`) and one
that drives off again released (``set_wheels``', :func:`bullet.release`) in the compiled tick,
the robots' body records (``RobotBody.brake``) set to match when the run ends. A tick that
ends an option done (an inspection done, an arrival at the depot) is made too, but for its
brakes and releases, the options' records and its physics steps: the run stops after it, and
the Python makes them (``PlantSim.hold``, ``set_wheels``, ``MissionSim._finish``,
``PlantSim.step``). Anything else stops the loop before the tick, with nothing of it done: an
option failed (an empty battery, the damage dose, the option time limit, a patrol point's
inspection of no time), a robot near another, a right of way to forget, a stall, a robot
stepping aside or recovering, a noise block used up, the dock's collision switches, a
contact begun or ended, the jam's token. The compiled tick works on copies of the robots'
state and commits them, its commands and its steps only when the whole tick was plain, so the
mission's Python then makes that tick from the state as it was.

The arithmetic is the plain loop's, operation for operation: numba gives CPython's floats for
``+ - * /``, ``%``, ``atan2``, ``sin``, ``cos`` and ``sqrt``, and :func:`pyhypot` is CPython's
``math.hypot`` (its ``vector_norm``), which libm's ``hypot`` is not. ``tests/test_fast_path.py``
compares the compiled loop with the plain one at full precision, tick by tick.

Where numba is not installed, or pybullet is not the build whose client table
:mod:`amarl_sim.sim.bullet` knows, the plain loop runs and makes the same records; so it does
with ``AMARL_PLAIN_LOOP=1`` in the environment.
"""

from __future__ import annotations

import math
import os

import numpy as np

from amarl_sim.models.noise import TRUNCATE_SIGMA, Localisation
from amarl_sim.sim.state import Phase
from amarl_sim.world import DEPOT

try:
    from numba import njit

    from amarl_sim.sim import bullet
except ImportError as exc:  # numba is optional
    UNAVAILABLE: str | None = f"numba is not installed ({exc})"
else:
    UNAVAILABLE = None

#: Set in the environment (to anything but "" or "0"), the mission runs its plain loop only.
PLAIN_LOOP_ENV = "AMARL_PLAIN_LOOP"

# -- the arrays' columns ----------------------------------------------------------------------
# Robot ints (one row a robot, in the mission's order).
(PHASE, BODY, J_LEFT, J_RIGHT, D_LEFT, D_RIGHT, BRAKED, PLACED, AT_DEPOT, TO_DEPOT, SEG, P0,
 PN, WZ, WZ_N, LZ, LZ_N, LOC_ON, ARRIVED, FINISHED, Q_LEFT, Q_RIGHT) = range(22)
N_INTS = 22
# Robot floats.
(LX, LY, YAW, DIST, DOSE, RATE, DRAWN, CAPACITY, DAMAGE, SHIELD, INSPECT_LEFT, OPT_T, SRX,
 SRY, STALL_T, BEST_LEFT, PROGRESS_T, WAIT_SINCE, V_CMD, WHEEL_NOISE, MAX_SPEED, WHEEL_R,
 WHEEL_SEP, WHEEL_MAX, EFFICIENCY, IDLE_W, INSPECT_W, TX, TY, LOC_A, LOC_B, SD_X, SD_Y, SD_YAW,
 E_X, E_Y, E_YAW, ROLLING, TORQUE_MAX, RECOVER_UNTIL, DWELL, ARRIVE_T, ARRIVE_J,
 ARRIVE_DOSE, BRAKE_L, BRAKE_R) = range(46)
N_FLOATS = 46
# Mission constants.
(DT, OPTION_LIMIT, DEPOT_X, DEPOT_Y, DOCK_R, STALL_S, LOOKAHEAD, ARRIVE_R, SLOW_R, TURN_R,
 MIN_FRACTION, JAM_S, CUT, STOP_AT_LIMITS, TRACKS_PROGRESS, JAM_TOKEN) = range(16)
N_PARAMS = 16
# Robot pairs (TrafficRules._pairs' order): ints and floats.
PAIR_A, PAIR_B, PAIR_DOCKED, PAIR_TOUCHING = range(4)
PAIR_TOUCH_M, PAIR_APART_M = range(2)
# Phases.
IDLE, TRAVEL, INSPECT, FAILED = range(4)
PHASE_CODE = {Phase.IDLE: IDLE, Phase.TRAVEL: TRAVEL, Phase.INSPECT: INSPECT, Phase.FAILED: FAILED}
#: The noise draws a robot's blocks hold at least when a run begins (MissionRobot.wheel_z and
#: its localisation's: 2 and 3 a tick), drawn ahead where fewer are left.
NOISE_AHEAD = 300
#: Doubles a robot's state read holds (pose 7, two wheels of 9).
STATE = 25
#: Where a wheel's angle, speed and motor torque sit in that read.
L_ANGLE, L_SPEED, L_TORQUE, R_ANGLE, R_SPEED, R_TORQUE = 7, 8, 15, 16, 17, 24
#: PlantSim's constants (physics.py): the settling steps, the speed below which a holding
#: robot brakes, the rolling resistance's smoothing speed, a braked body's sleep threshold.
SETTLE_STEPS, STOPPED_RADPS, ROLLING_SMOOTH_RADPS, BRAKED_SLEEP = 30, 0.3, 0.1, 1.0

# -- why a run stopped -------------------------------------------------------------------------
#: The run's codes: it ran its ticks, nobody is busy, the time limit; "option done", a tick
#: that ends an option done, made but for its brakes and releases, the options' records and
#: its steps, which the Python then makes (PlantSim.hold, set_wheels, MissionSim._finish and
#: PlantSim.step); then the ticks it left to the mission's Python whole, by the first reason
#: found.
STOPS = (
    "ticks", "idle", "time limit", "option done", "option end", "near", "right of way", "stall",
    "noise block", "dock switch", "contact", "jam token", "not plain",
)
(RAN, NOBODY_BUSY, TIME_LIMIT, DONE, OPTION_END, NEAR, RIGHT_OF_WAY, STALL, NOISE_BLOCK,
 DOCK_SWITCH, CONTACT, JAM, NOT_PLAIN) = range(len(STOPS))
#: A robot's command of the tick (``cmd[i, 0]``): none, its wheels' velocity motors at
#: ``cmd[i, 1:3]``, its brake (PlantSim.hold), its brake released and the motors at
#: ``cmd[i, 1:3]`` (PlantSim.set_wheels): made by the compiled loop (bullet.brake, release),
#: but in a tick that ends an option done, where the Python makes them.
NO_COMMAND, VELOCITY, BRAKE, RELEASE = 0.0, 1.0, 2.0, 3.0
PLAIN = -1

_DBL_MIN = 2.2250738585072014e-308
_SPLIT = 134217729.0  # 2**27 + 1: Veltkamp's split of a double into two halves

if UNAVAILABLE is None:

    @njit(cache=True)
    def _norm(a, b, mx):
        """CPython 3.11's ``vector_norm`` of (a, b), both finite, ``0 < mx = max(a, b)``."""
        _, e = math.frexp(mx)
        scale = math.ldexp(1.0, -e)
        csum, frac1, frac2, frac3 = 1.0, 0.0, 0.0, 0.0
        for x in (a, b):
            x *= scale
            t = x * _SPLIT
            hi = t - (t - x)
            lo = x - hi
            x = hi * hi
            old = csum
            csum += x
            frac1 += (old - csum) + x
            x = 2.0 * hi * lo
            old = csum
            csum += x
            frac2 += (old - csum) + x
            frac3 += lo * lo
        h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
        t = h * _SPLIT
        hi = t - (t - h)
        lo = h - hi
        x = -hi * hi
        old = csum
        csum += x
        frac1 += (old - csum) + x
        x = -2.0 * hi * lo
        old = csum
        csum += x
        frac2 += (old - csum) + x
        x = -lo * lo
        old = csum
        csum += x
        frac3 += (old - csum) + x
        x = csum - 1.0 + (frac1 + frac2 + frac3)
        return (h + x / (2.0 * h)) / scale

    @njit(cache=True)
    def pyhypot(x, y):
        """``math.hypot(x, y)`` as CPython 3.11 computes it (correctly rounded in nearly every
        case; libm's ``hypot``, which numba calls, is not: 1,241 of 200,000 random pairs
        differ, benchmarks/results/compiled_floor.md)."""
        a, b = abs(x), abs(y)
        mx = 0.0
        nan = False
        for v in (a, b):
            nan |= math.isnan(v)
            if v > mx:
                mx = v
        if math.isinf(mx):
            return mx
        if nan:
            return math.nan
        if mx == 0.0:
            return mx
        _, e = math.frexp(mx)
        if e < -1023:  # subnormal: scaled up first, as CPython does
            return _DBL_MIN * _norm(a / _DBL_MIN, b / _DBL_MIN, mx / _DBL_MIN)
        return _norm(a, b, mx)

    @njit(cache=True)
    def _wrap(a):
        return (a + math.pi) % (2.0 * math.pi) - math.pi

    @njit(cache=True)
    def _dist_to_seg(x, y, segs, k):
        ax, ay, sx, sy, l2 = segs[k, 0], segs[k, 1], segs[k, 2], segs[k, 3], segs[k, 4]
        if l2 < 1e-12:
            return pyhypot(x - ax, y - ay)
        t = ((x - ax) * sx + (y - ay) * sy) / l2
        t = (t if t > 0.0 else 0.0) if t < 1.0 else 1.0
        return pyhypot(x - ax - t * sx, y - ay - t * sy)

    @njit(cache=True)
    def _lookahead(ti, i, x, y, pts, segs, lookahead_m):
        """:meth:`PurePursuit.lookahead_point` (its ``_project`` first): the robot's segment
        index advanced in ``ti``; returns the point."""
        p0, pn = ti[i, P0], ti[i, PN]
        seg = ti[i, SEG]
        last = pn - 2  # the last segment's index
        if seg < last:
            here = _dist_to_seg(x, y, segs, p0 + seg)
            while seg < last:
                ahead = _dist_to_seg(x, y, segs, p0 + seg + 1)
                if not ahead <= here:
                    break
                seg, here = seg + 1, ahead
            ti[i, SEG] = seg
        plast = pn - 1
        if plast == 0:
            return pts[p0, 0], pts[p0, 1]
        k = p0 + seg
        ax, ay, sx, sy, seg_len = segs[k, 0], segs[k, 1], segs[k, 2], segs[k, 3], segs[k, 5]
        if seg_len < 1e-9:
            px, py = ax, ay
        else:
            t = ((x - ax) * sx + (y - ay) * sy) / seg_len
            t = 0.0 if t < 0.0 else (seg_len if t > seg_len else t)
            px, py = ax + sx * t / seg_len, ay + sy * t / seg_len
        remaining = lookahead_m
        j = seg
        nx, ny = pts[p0 + j + 1, 0], pts[p0 + j + 1, 1]
        d = pyhypot(nx - px, ny - py)
        while not d >= remaining and j + 1 < plast:
            remaining -= d
            px, py = nx, ny
            j += 1
            nx, ny = pts[p0 + j + 1, 0], pts[p0 + j + 1, 1]
            d = segs[p0 + j, 5]
        if d < 1e-9:
            return nx, ny
        f = remaining / d if remaining < d else 1.0
        return px + (nx - px) * f, py + (ny - py) * f

    @njit(cache=True)
    def _pursue(ti, tf, i, x, y, yaw, pts, segs, pf):
        """:meth:`PurePursuit.command`: (v, omega, arrived)."""
        max_speed = tf[i, MAX_SPEED]
        p0, pn = ti[i, P0], ti[i, PN]
        gx, gy = pts[p0 + pn - 1, 0], pts[p0 + pn - 1, 1]
        dist_goal = pyhypot(gx - x, gy - y)
        on_last = ti[i, SEG] >= pn - 2
        if dist_goal < pf[ARRIVE_R] and on_last:
            return 0.0, 0.0, True
        lx, ly = _lookahead(ti, i, x, y, pts, segs, pf[LOOKAHEAD])
        alpha = _wrap(math.atan2(ly - y, lx - x) - yaw)
        dl = pyhypot(lx - x, ly - y)
        dl = dl if dl > 1e-6 else 1e-6
        if abs(alpha) > pf[TURN_R]:
            return 0.0, math.copysign(2.0 * max_speed / pf[LOOKAHEAD], alpha), False
        c = math.cos(alpha)
        v = max_speed * c if c > 0.0 else 0.0
        if on_last and dist_goal < pf[SLOW_R]:
            ramp = dist_goal / pf[SLOW_R]
            v *= ramp if ramp > pf[MIN_FRACTION] else pf[MIN_FRACTION]
        floor = pf[MIN_FRACTION] * max_speed
        v = v if v > floor else floor
        omega = 2.0 * v * math.sin(alpha) / dl
        return v, omega, False

    @njit(cache=True)
    def _hold(ti, tf, st, i, steps, cmd):
        """:meth:`PlantSim.hold`: nothing where braked, the velocity motors at 0 while the
        wheels turn, else the brake (the Python's call: the robot braked from here on)."""
        if ti[i, BRAKED]:
            return PLAIN
        wl, wr = abs(st[i, L_SPEED]), abs(st[i, R_SPEED])
        settling = steps - ti[i, PLACED] < SETTLE_STEPS
        if settling or (wl if wl >= wr else wr) > STOPPED_RADPS:
            cmd[i, 0], cmd[i, 1], cmd[i, 2] = VELOCITY, 0.0, 0.0
        else:
            cmd[i, 0] = BRAKE
            ti[i, BRAKED] = 1
            tf[i, BRAKE_L], tf[i, BRAKE_R] = st[i, L_ANGLE], st[i, R_ANGLE]
        return PLAIN

    @njit(cache=True)
    def _decide(ti, tf, i, seen, docked, others, row):
        """:meth:`TrafficRules.decide` where nobody is near: 0 (go), 1 (wait), or a stop."""
        n = ti.shape[0]
        x, y = seen[i, 0], seen[i, 1]
        if docked[i]:
            for o in range(i):
                if ti[o, PHASE] == TRAVEL and docked[o] and \
                        pyhypot(seen[o, 0] - x, seen[o, 1] - y) < 2.5:
                    return 1
            return 0
        for o in range(n):
            if o == i or docked[o]:
                continue
            d = pyhypot(seen[o, 0] - x, seen[o, 1] - y)
            if d > others[i, o, 2]:
                if row[i, o]:
                    return RIGHT_OF_WAY
            elif d <= others[i, o, 1]:
                return NEAR
        return 0

    @njit(cache=True)
    def _drive(ti, tf, i, t, steps, seen, docked, st, cmd, pts, segs, wz, others, row, pf):
        """:meth:`MissionSim._drive` of a robot following its path: ``PLAIN`` or a stop."""
        if t < tf[i, RECOVER_UNTIL]:
            return NOT_PLAIN  # recovering from a stall
        x, y, yaw = seen[i, 0], seen[i, 1], seen[i, 2]
        v, omega, arrived = _pursue(ti, tf, i, x, y, yaw, pts, segs, pf)
        if arrived:
            # At a patrol point the inspection begins (its time drawn ahead, DWELL); at the
            # depot the option ends at once (its record the Python's: FINISHED).
            if not ti[i, TO_DEPOT] and not tf[i, DWELL] > 0.0:
                return OPTION_END
            cmd[i, 0] = RELEASE if ti[i, BRAKED] else VELOCITY
            cmd[i, 1], cmd[i, 2] = 0.0, 0.0
            ti[i, BRAKED] = 0
            tf[i, ARRIVE_T], tf[i, ARRIVE_J], tf[i, ARRIVE_DOSE] = t, tf[i, DRAWN], tf[i, DOSE]
            ti[i, PHASE], ti[i, ARRIVED] = INSPECT, 1
            if ti[i, TO_DEPOT]:
                tf[i, INSPECT_LEFT] = 0.0
                ti[i, FINISHED] = 1
            else:
                tf[i, INSPECT_LEFT] = tf[i, DWELL]
            return PLAIN
        if pf[TRACKS_PROGRESS] != 0.0:
            left = pyhypot(tf[i, TX] - x, tf[i, TY] - y)
            if left < tf[i, BEST_LEFT] - 0.5:
                tf[i, BEST_LEFT], tf[i, PROGRESS_T] = left, t
        action = _decide(ti, tf, i, seen, docked, others, row)
        if action > 1:
            return action
        if action == 0:
            tf[i, WAIT_SINCE] = math.nan
        elif math.isnan(tf[i, WAIT_SINCE]):
            tf[i, WAIT_SINCE] = t
        if action == 1:
            v, omega = 0.0, 0.0
        # MissionSim._set_twist
        tf[i, V_CMD] = v
        if v == 0.0 and omega == 0.0:
            why = _hold(ti, tf, st, i, steps, cmd)
            if why != PLAIN:
                return why
        else:
            half = omega * tf[i, WHEEL_SEP] / 2.0
            wl = (v - half) / tf[i, WHEEL_R]
            wr = (v + half) / tf[i, WHEEL_R]
            m = abs(wl) if abs(wl) >= abs(wr) else abs(wr)
            if m > tf[i, WHEEL_MAX]:
                k = tf[i, WHEEL_MAX] / m
                wl, wr = wl * k, wr * k
            noise = tf[i, WHEEL_NOISE]
            if noise > 0.0:
                j = ti[i, WZ]
                if j + 2 > ti[i, WZ_N]:
                    return NOISE_BLOCK
                zl, zr = wz[i, j], wz[i, j + 1]
                ti[i, WZ] = j + 2
                cut = pf[CUT]
                zl = cut if zl > cut else (-cut if zl < -cut else zl)
                zr = cut if zr > cut else (-cut if zr < -cut else zr)
                wl *= 1.0 + noise * zl
                wr *= 1.0 + noise * zr
            cmd[i, 0] = RELEASE if ti[i, BRAKED] else VELOCITY
            cmd[i, 1], cmd[i, 2] = wl, wr
            ti[i, BRAKED] = 0
        # The stall clock.
        if pyhypot(tf[i, LX] - tf[i, SRX], tf[i, LY] - tf[i, SRY]) > 0.1 or action == 1:
            tf[i, SRX], tf[i, SRY], tf[i, STALL_T] = tf[i, LX], tf[i, LY], t
        elif t - tf[i, STALL_T] > pf[STALL_S]:
            return STALL
        return PLAIN

    @njit(cache=True)
    def _tick(handle, t, steps, ti, tf, pf, pts, segs, wz, lz, terms, others, row, pi, pp,
              st, seen, docked, cmd, slot):
        """One control tick on ``ti``/``tf`` (copies of the robots' state): ``PLAIN`` with
        the tick's commands in ``cmd``, or the first reason it is not plain."""
        n = ti.shape[0]
        dt = pf[DT]
        for i in range(n):
            row_i = st[i]
            bullet.read_state(handle, np.int32(ti[i, BODY]), np.int32(ti[i, J_LEFT]),
                              np.int32(ti[i, J_RIGHT]), slot, row_i)
            cmd[i, 0] = NO_COMMAND
        # TrafficRules.observe: who stands in the dock (true poses), the jam's token.
        for i in range(n):
            docked[i] = pyhypot(st[i, 0] - pf[DEPOT_X], st[i, 1] - pf[DEPOT_Y]) < pf[DOCK_R]
        if pf[JAM_TOKEN] != 0.0:
            for i in range(n):
                if ti[i, PHASE] == TRAVEL and not docked[i] and \
                        t - tf[i, PROGRESS_T] > pf[JAM_S]:
                    return JAM
        # What the controllers see: each robot's localised pose.
        for i in range(n):
            qx, qy, qz, qw = st[i, 3], st[i, 4], st[i, 5], st[i, 6]
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            st[i, 2] = yaw  # z is not read: the row's third double holds the yaw from here
            if ti[i, LOC_ON]:
                j = ti[i, LZ]
                if j + 3 > ti[i, LZ_N]:
                    return NOISE_BLOCK
                ti[i, LZ] = j + 3
                a, b = tf[i, LOC_A], tf[i, LOC_B]
                ex = tf[i, E_X] = a * tf[i, E_X] + b * tf[i, SD_X] * lz[i, j]
                ey = tf[i, E_Y] = a * tf[i, E_Y] + b * tf[i, SD_Y] * lz[i, j + 1]
                eyaw = tf[i, E_YAW] = a * tf[i, E_YAW] + b * tf[i, SD_YAW] * lz[i, j + 2]
                seen[i, 0], seen[i, 1], seen[i, 2] = st[i, 0] + ex, st[i, 1] + ey, yaw + eyaw
            else:
                seen[i, 0], seen[i, 1], seen[i, 2] = st[i, 0], st[i, 1], yaw
        for i in range(n):
            phase = ti[i, PHASE]
            if phase != TRAVEL:
                why = _hold(ti, tf, st, i, steps, cmd)
                if why != PLAIN:
                    return why
                if phase == FAILED:
                    continue
            x, y = st[i, 0], st[i, 1]
            tf[i, DIST] += pyhypot(x - tf[i, LX], y - tf[i, LY])
            tf[i, LX], tf[i, LY], tf[i, YAW] = x, y, st[i, 2]
            is_docked = ti[i, AT_DEPOT] != 0 and (phase == IDLE or ti[i, TO_DEPOT] != 0)
            total = 0.0
            for k in range(terms.shape[1]):
                dx, dy = x - terms[i, k, 0], y - terms[i, k, 1]
                d2 = dx * dx + dy * dy
                r2 = terms[i, k, 3]
                total += terms[i, k, 2] / (d2 if d2 > r2 else r2)
            rate = tf[i, SHIELD] * total / 3600.0
            if not (is_docked and phase != TRAVEL):
                added = 0.5 * (tf[i, RATE] + rate) * dt
                tf[i, DOSE] += added
            tf[i, RATE] = rate
            if ti[i, BRAKED]:
                drive = 0.0
            else:
                mech = 0.0
                pw = st[i, L_TORQUE] * st[i, L_SPEED]
                if pw > 0.0:
                    mech += pw
                pw = st[i, R_TORQUE] * st[i, R_SPEED]
                if pw > 0.0:
                    mech += pw
                drive = mech / tf[i, EFFICIENCY]
            inspecting = phase == INSPECT and ti[i, TO_DEPOT] == 0
            power = drive + tf[i, IDLE_W] + (tf[i, INSPECT_W] if inspecting else 0.0)
            if not is_docked or phase == TRAVEL:
                tf[i, DRAWN] += power * dt
            if phase == IDLE:
                continue
            if pf[STOP_AT_LIMITS] != 0.0 and (
                tf[i, DRAWN] >= tf[i, CAPACITY] or tf[i, DOSE] / tf[i, DAMAGE] >= 1.0
            ):
                return OPTION_END
            if t - tf[i, OPT_T] > pf[OPTION_LIMIT]:
                return OPTION_END
            if phase == INSPECT:
                tf[i, INSPECT_LEFT] -= dt
                if tf[i, INSPECT_LEFT] <= 1e-9:
                    ti[i, FINISHED] = 1  # the option is done: its record the Python's
            else:
                why = _drive(ti, tf, i, t, steps, seen, docked, st, cmd, pts, segs, wz,
                             others, row, pf)
                if why != PLAIN:
                    return why
        # The dock's collision switches and the contacts: plain only where none changes.
        for k in range(pi.shape[0]):
            a, b = pi[k, PAIR_A], pi[k, PAIR_B]
            in_dock = docked[a] or docked[b]
            was = pi[k, PAIR_DOCKED] != 0
            if not in_dock and was:
                in_dock = pyhypot(tf[a, LX] - tf[b, LX], tf[a, LY] - tf[b, LY]) \
                    < pp[k, PAIR_APART_M]
            if in_dock != was:
                return DOCK_SWITCH
            if was:
                continue
            dx, dy = st[a, 0] - st[b, 0], st[a, 1] - st[b, 1]
            s2 = dx * dx + dy * dy
            lim = pp[k, PAIR_TOUCH_M] * pp[k, PAIR_TOUCH_M]
            # The Python squares by pow(), which may differ from x * x in the last bit:
            # within a hair of the threshold, the tick is left to it.
            if abs(s2 - lim) <= 1e-12 * lim or (s2 < lim) != (pi[k, PAIR_TOUCHING] != 0):
                return CONTACT
        return PLAIN

    @njit(cache=True)
    def run_ticks(handle, max_ticks, t, limit, steps, every, ri, rf, pf, pts, segs, wz, lz,
                  terms, others, row, pi, pp, docked_out, cmd, timer):
        """Plain control ticks, each with its ``every`` physics steps, from time ``t`` and
        step ``steps``, until ``max_ticks`` ran, nobody is busy, ``t`` reaches ``limit`` or
        the next tick is not plain. Returns (ticks run, time, steps, why it stopped); where
        it stopped for ``DONE``, its last tick is made but for the brakes and releases
        ``cmd`` holds, the options' records and its physics steps, which are the caller's.

        ``timer``: empty, or two floats to which each step's thread CPU time (s) and the
        steps are added (a benchmark's floor: CompiledLoop.step_timer)."""
        n = ri.shape[0]
        ti, tf = np.empty_like(ri), np.empty_like(rf)
        st = np.zeros((n, STATE))
        seen = np.zeros((n, 3))
        docked = np.zeros(n, np.bool_)
        slot = np.zeros(1, np.uint64)
        ticks, why = 0, RAN
        dt = pf[DT]
        timed = timer.shape[0] > 0
        timespec = np.zeros(2, np.int64)
        zeros = np.zeros(3)
        while ticks < max_ticks:
            busy = False
            for i in range(n):
                if ri[i, PHASE] == TRAVEL or ri[i, PHASE] == INSPECT:
                    busy = True
            if not busy:
                why = NOBODY_BUSY
                break
            if t >= limit:
                why = TIME_LIMIT
                break
            ti[:] = ri
            tf[:] = rf
            why = _tick(handle, t, steps, ti, tf, pf, pts, segs, wz, lz, terms, others, row,
                        pi, pp, st, seen, docked, cmd, slot)
            if why != PLAIN:
                break
            why = RAN
            ri[:] = ti
            rf[:] = tf
            docked_out[:] = docked
            handover = False
            for i in range(n):
                if ri[i, FINISHED]:
                    handover = True
                if cmd[i, 0] == VELOCITY:
                    bullet.velocity_command(
                        handle, np.int32(ri[i, BODY]), np.int32(ri[i, D_LEFT]),
                        np.int32(ri[i, D_RIGHT]), cmd[i, 1], cmd[i, 2], rf[i, TORQUE_MAX])
            if handover:
                ticks += 1
                why = DONE
                break
            # The brakes (PlantSim.hold) and releases (set_wheels), robot by robot after the
            # velocity motors, as the Python makes them.
            for i in range(n):
                kind = cmd[i, 0]
                if kind == BRAKE:
                    bullet.brake(
                        handle, np.int32(ri[i, BODY]), np.int32(ri[i, J_LEFT]),
                        np.int32(ri[i, J_RIGHT]), np.int32(ri[i, Q_LEFT]),
                        np.int32(ri[i, Q_RIGHT]), np.int32(ri[i, D_LEFT]),
                        np.int32(ri[i, D_RIGHT]), rf[i, BRAKE_L], rf[i, BRAKE_R],
                        rf[i, TORQUE_MAX], BRAKED_SLEEP, zeros)
                elif kind == RELEASE:
                    bullet.release(handle, np.int32(ri[i, BODY]))
                    bullet.velocity_command(
                        handle, np.int32(ri[i, BODY]), np.int32(ri[i, D_LEFT]),
                        np.int32(ri[i, D_RIGHT]), cmd[i, 1], cmd[i, 2], rf[i, TORQUE_MAX])
            # PlantSim.step: the period's rolling resistance, from the wheel speeds read.
            for i in range(n):
                if ri[i, BRAKED]:
                    cmd[i, 0] = NO_COMMAND
                    continue
                cap = rf[i, ROLLING]
                k = cap / ROLLING_SMOOTH_RADPS
                tl, tr = k * st[i, L_SPEED], k * st[i, R_SPEED]
                tl = tl if tl < cap else cap
                tr = tr if tr < cap else cap
                cmd[i, 0] = VELOCITY  # here: its rolling-resistance torques
                cmd[i, 1] = -(tl if tl > -cap else -cap)
                cmd[i, 2] = -(tr if tr > -cap else -cap)
            for _ in range(every):
                for i in range(n):
                    if cmd[i, 0] != NO_COMMAND:
                        bullet.torque_command(
                            handle, np.int32(ri[i, BODY]), np.int32(ri[i, D_LEFT]),
                            np.int32(ri[i, D_RIGHT]), cmd[i, 1], cmd[i, 2])
                if timed:
                    c0 = bullet.thread_cpu_s(timespec)
                    bullet.step(handle)
                    timer[0] += bullet.thread_cpu_s(timespec) - c0
                    timer[1] += 1.0
                else:
                    bullet.step(handle)
            steps += every
            t += dt
            ticks += 1
        return ticks, t, steps, why


_warm: list[bool] = []  # whether this process has loaded the compiled code (warm_up)


def warm_up() -> None:
    """Load the compiled loop's code (numba's cache; compiled where there is none, once per
    machine, some seconds) and find pybullet's client table, once per process: done by the
    first :class:`CompiledLoop`, or beforehand by a benchmark that times what comes after."""
    if _warm or UNAVAILABLE is not None:
        return
    run_ticks(0, 1, 0.0, 0.0, 0, 1, np.zeros((0, N_INTS), np.int64), np.zeros((0, N_FLOATS)),
              np.zeros(N_PARAMS), np.zeros((1, 2)), np.zeros((1, 6)), np.zeros((0, 1)),
              np.zeros((0, 1)), np.zeros((0, 1, 4)), np.zeros((0, 0, 3)),
              np.zeros((0, 0), np.int8), np.zeros((0, 4), np.int64), np.zeros((0, 2)),
              np.zeros(0, np.bool_), np.zeros((0, 3)), np.zeros(0))
    try:
        bullet.client_table()
    except RuntimeError:
        pass  # said again where a mission asks for a handle
    _warm.append(True)


def plain_loop_asked() -> bool:
    """Whether the environment asks for the plain loop only (:data:`PLAIN_LOOP_ENV`)."""
    return os.environ.get(PLAIN_LOOP_ENV, "") not in ("", "0")


class CompiledLoop:
    """A mission's plain ticks run compiled (module docstring), its state copied into arrays
    before each run and back after it.

    Args:
        ms: the mission (a :class:`~amarl_sim.sim.mission.MissionSim`).
        strict: raise the RuntimeError of :func:`amarl_sim.sim.bullet.client_handle` where the
            plant's client cannot be reached through the C API; else leave every tick to the
            Python from then on (:attr:`disabled` says why).
    """

    #: Ticks left to the Python after a run that could not make its first one, at most.
    MAX_BACKOFF = 16
    #: A benchmark's timer of the compiled loop's physics steps (``benchmarks/
    #: training_floor.py``): two floats, thread CPU seconds in the steps and the steps.
    step_timer: np.ndarray | None = None
    _UNTIMED = np.zeros(0)

    def __init__(self, ms, strict: bool = False) -> None:
        if UNAVAILABLE is not None:
            raise RuntimeError(UNAVAILABLE)
        warm_up()
        self.ms = ms
        self.strict = strict
        #: Why the compiled loop is off for this mission (None: it is on).
        self.disabled: str | None = None
        self._handle_of: tuple | None = None
        self._handle = 0
        self._robots_of = None  # (the plant's robots, the fleet) the static columns hold
        self._paths_of: list = []  # each robot's PurePursuit the path arrays hold
        self._blocks_of: list = []  # each robot's (wheel, localisation) noise blocks held
        self._backoff = self._skip = 0
        #: Ticks run compiled, and the runs' stops by reason (``STOPS``): what the benchmark
        #: and the tests read.
        self.ticks = 0
        self.stops = dict.fromkeys(STOPS, 0)
        n = len(ms.robots)
        self.ri = np.zeros((n, N_INTS), np.int64)
        self.rf = np.zeros((n, N_FLOATS))
        self.docked = np.zeros(n, np.bool_)
        self.cmd = np.zeros((n, 3))  # the last tick's commands (the column's kinds: VELOCITY..)
        self.wz = np.zeros((n, 1))
        self.lz = np.zeros((n, 1))
        self.pts = np.zeros((1, 2))
        self.segs = np.zeros((1, 6))
        rules = ms.rules
        ids = list(ms.robots)
        at = {rid: k for k, rid in enumerate(ids)}
        self._ids = ids
        self._at = at
        self.row = np.zeros((n, n), np.int8)  # the pairs with a right of way (rows and columns)
        self._row_set = False
        self.terms = np.zeros((n, 0, 4))
        self._static_i: list[list[int]] = []
        self._static_f: list[list[float]] = []
        self._terms_of: list = [None] * n
        self._p0pn = [(0, 0)] * n  # where each robot's path starts in pts, and its points
        self.others = np.zeros((n, n, 3))
        for rid, row in rules._others.items():
            for o, need, close, far in row:
                self.others[at[rid], at[o.rid]] = (need, close, far)
        self._pairs = [(at[a], at[b], (a, b)) for a, b, _ in rules._pairs]
        self.pp = np.array(
            [(touch, rules._radii[a] + rules._radii[b] + 0.05) for a, b, touch in rules._pairs]
            or np.zeros((0, 2)), dtype=float,
        ).reshape(-1, 2)
        self.pi = np.zeros((len(self._pairs), 4), np.int64)
        for k, (a, b, _) in enumerate(self._pairs):
            self.pi[k, PAIR_A], self.pi[k, PAIR_B] = a, b
        traffic, ctrl = ms.traffic, ms.ctrl_settings
        dx, dy = ms.world.depot.at
        self.pf = np.array([
            ms.dt_ctrl, ms.world.mission.option_time_limit_s, dx, dy, traffic.dock_radius_m,
            traffic.stall_s, ctrl.lookahead_m, ctrl.arrive_radius_m, ctrl.slow_radius_m,
            ctrl.turn_in_place_rad, ctrl.min_speed_fraction, traffic.jam_s, TRUNCATE_SIGMA,
            float(ms.stop_at_limits), float(rules.tracks_progress), float(rules.jam_token),
        ])

    # -- the run ----------------------------------------------------------------------------

    def run(self, limit: float, ended: list) -> int:
        """Plain ticks from now until one is not, or until ``limit`` (s); returns how many
        ran (0: the mission's Python makes the next tick). The options that ended in the
        last of them are appended to ``ended``."""
        if self._skip > 0:
            self._skip -= 1
            return 0
        if self.disabled is not None or not self._plain_state():
            return 0
        ms, sim = self.ms, self.ms.sim
        try:
            self._load()
        except RuntimeError as exc:  # the C API's handle of this client not found
            if self.strict:
                raise
            self.disabled = str(exc)
            return 0
        ticks, t, steps, why = run_ticks(
            self._handle, 1 << 30, ms.time_s, float(limit), sim.steps,
            sim.settings.control_every,
            self.ri, self.rf, self.pf, self.pts, self.segs, self.wz, self.lz, self.terms,
            self.others, self.row, self.pi, self.pp, self.docked, self.cmd,
            self._UNTIMED if self.step_timer is None else self.step_timer,
        )
        self.stops[STOPS[why]] += 1
        if ticks == 0:
            self._backoff = min(2 * self._backoff + 1, self.MAX_BACKOFF)
            self._skip = self._backoff
            return 0
        self._backoff = 0
        self.ticks += ticks
        ms.time_s, sim.steps = t, steps
        done_tick = why == DONE
        commands = self.cmd.tolist() if done_tick else None
        self._store(commands)
        if done_tick:  # the last tick's brakes, releases and options done, then its steps
            finished = self.ri[:, FINISHED].tolist()
            for rid, (kind, left, right), done in zip(self._ids, commands, finished,
                                                      strict=True):
                if kind == BRAKE:
                    sim.hold(rid)
                elif kind == RELEASE:
                    sim.set_wheels(rid, left, right)
                if done:
                    ended.append(ms._finish(ms.robots[rid], True, "done"))
            sim.step(sim.settings.control_every)
            ms.time_s += ms.dt_ctrl
        return ticks

    def _plain_state(self) -> bool:
        """What the Python alone handles, checked before the arrays are filled: the plant's
        first step or kept bodies to place, a period begun, a broken drive, the jam's token
        held, a robot blocked, stepping aside or to rejoin its path."""
        ms, sim = self.ms, self.ms.sim
        rules = ms.rules
        if sim.steps == 0 or sim._to_place or sim.steps % sim.settings.control_every:
            return False
        if ms.broken or rules._token is not None or rules._blocked_by:
            return False
        travel = Phase.TRAVEL
        for r in ms.robots.values():
            phase = r.phase
            if phase == travel and (r.mode != "go" or r.rejoin or r.ctrl is None):
                return False
            if r.dose._last_rate is None or type(r.localisation) is not Localisation:
                return False  # not started, or a runtime scenario's drift
        return True

    def _static(self) -> None:
        """The columns that hold for the plant's robots as added: bodies, joints, the
        joints' velocity indices, the types' constants (a runtime scenario may give the
        mission another fleet or plant: read again where the robots dict is new)."""
        ms, sim = self.ms, self.ms.sim
        from amarl_sim.sim.physics import p

        self._static_i, self._static_f = [], []
        for rid, r in ms.robots.items():
            rb = sim.robots[rid]
            rtype = ms.fleet.types[r.index]
            ri, rf = [0] * N_INTS, [0.0] * N_FLOATS
            ri[BODY] = rb.body
            ri[J_LEFT], ri[J_RIGHT] = rb.wheels
            (ri[Q_LEFT], ri[D_LEFT]), (ri[Q_RIGHT], ri[D_RIGHT]) = (
                p.getJointInfo(rb.body, j, physicsClientId=sim.client)[3:5] for j in rb.wheels
            )
            loc = r.localisation
            ri[LOC_ON] = int(loc.active)
            rf[MAX_SPEED] = rtype.max_speed_mps
            rf[WHEEL_R], rf[WHEEL_SEP] = rtype.wheel_radius_m, rtype.wheel_separation_m
            rf[WHEEL_MAX] = rtype.max_wheel_speed_radps
            rf[EFFICIENCY] = rtype.motor_efficiency
            rf[IDLE_W], rf[INSPECT_W] = rtype.idle_power_w, rtype.inspection_power_w
            rf[LOC_A], rf[LOC_B] = loc._a, loc._b
            rf[SD_X], rf[SD_Y], rf[SD_YAW] = loc._sd
            rf[TORQUE_MAX] = rtype.max_wheel_torque_nm
            self._static_i.append(ri)
            self._static_f.append(rf)
        key = (sim.client, id(sim.robots))
        if self._handle_of != key:
            from amarl_sim.sim import bullet as capi

            self._handle = capi.client_handle(sim.client, self._static_i[0][BODY])
            self._handle_of = key
        self._robots_of = (sim.robots, ms.fleet)
        self._paths_of = [None] * len(ms.robots)
        self._blocks_of = [(None, None)] * len(ms.robots)
        self._terms_of: list = [None] * len(ms.robots)

    def _load(self) -> None:
        """The robots' state now into the arrays: each robot's row made as a list (its type's
        columns kept from :meth:`_static`), the arrays made from them at once."""
        ms, sim = self.ms, self.ms.sim
        held = self._robots_of
        if held is None or held[0] is not sim.robots or held[1] is not ms.fleet:
            self._static()
        locations, rules, bodies = ms.world.locations, ms.rules, sim.robots
        codes, depot, travel = PHASE_CODE, DEPOT, Phase.TRAVEL
        inspection_s = ms.world.mission.inspection_s
        rows_i, rows_f = [], []
        paths_new = terms_new = False
        for i, r in enumerate(ms.robots.values()):
            rb = bodies[r.rid]
            ri, rf = self._static_i[i][:], self._static_f[i][:]
            phase = r.phase
            ri[PHASE] = codes[phase]
            ri[BRAKED] = rb.brake is not None
            ri[PLACED] = rb.placed_step
            ri[AT_DEPOT] = r.location == depot
            target = r.target
            ri[TO_DEPOT] = target == depot
            ctrl = r.ctrl
            if ctrl is not None:
                ri[SEG] = ctrl.seg
            if ctrl is not self._paths_of[i]:
                paths_new = True
            ri[P0], ri[PN] = self._p0pn[i]
            wheel, loc = r.wheel_z, r.localisation
            wheel.top_up(NOISE_AHEAD)
            loc._z.top_up(NOISE_AHEAD)
            ri[WZ], ri[WZ_N] = wheel._i, len(wheel._values)
            ri[LZ], ri[LZ_N] = loc._z._i, len(loc._z._values)
            rows_i.append(ri)
            dose, battery = r.dose, r.battery
            rf[LX], rf[LY] = r.last_xy
            rf[YAW], rf[DIST], rf[DOSE], rf[RATE] = r.yaw, r.distance_m, dose.dose_gy, \
                dose._last_rate
            rf[DRAWN], rf[CAPACITY] = battery.drawn_j, battery.capacity_j
            rf[DAMAGE], rf[SHIELD] = dose.damage_dose_gy, dose.shielding
            rf[INSPECT_LEFT], rf[OPT_T] = r.inspect_left_s, r.opt_start_t
            rf[SRX], rf[SRY] = r.stall_ref
            rf[STALL_T], rf[BEST_LEFT], rf[PROGRESS_T] = r.stall_t, r.best_left_m, r.progress_t
            rf[WAIT_SINCE] = math.nan if r.wait_since is None else r.wait_since
            rf[V_CMD], rf[WHEEL_NOISE] = r.v_cmd, r.wheel_noise
            if target is not None:
                rf[TX], rf[TY] = locations[target].at
            rf[E_X], rf[E_Y], rf[E_YAW] = loc._e
            rf[ROLLING], rf[RECOVER_UNTIL] = rb.rolling_nm, r.recover_until
            if rb.brake is not None:
                rf[BRAKE_L], rf[BRAKE_R] = rb.brake
            if phase == travel and target != depot:
                rf[DWELL] = inspection_s * ms.dwell_factor(r)  # as MissionSim._dwell_s
            rows_f.append(rf)
            terms = dose._terms()
            if terms is not self._terms_of[i]:
                terms_new = True
            if wheel._values is not self._blocks_of[i][0] or \
                    loc._z._values is not self._blocks_of[i][1]:
                self._load_blocks(i, r)
        self.ri = np.array(rows_i, dtype=np.int64)
        self.rf = np.array(rows_f)
        if paths_new:
            self._load_paths()
        if terms_new:
            self._load_terms()
        if rules._right_of_way or self._row_set:
            self.row[:] = 0
            self._row_set = bool(rules._right_of_way)
            at = self._at
            for a, b in rules._right_of_way:
                self.row[at[a], at[b]] = self.row[at[b], at[a]] = 1
        pi, docked_pairs, in_contact = self.pi, rules._docked_pairs, rules._in_contact
        for k, (_, _, pair) in enumerate(self._pairs):
            pi[k, PAIR_DOCKED] = pair in docked_pairs
            pi[k, PAIR_TOUCHING] = pair in in_contact

    def _load_terms(self) -> None:
        """Every robot's dose-rate terms (the sources as its meter reads them)."""
        terms = [r.dose._terms() for r in self.ms.robots.values()]
        self._terms_of = terms
        width = max(len(x) for x in terms)
        self.terms = np.zeros((len(terms), width, 4))
        for i, x in enumerate(terms):
            if x:
                self.terms[i, :len(x)] = x

    def _load_blocks(self, i: int, r) -> None:
        """Robot ``i``'s noise blocks (its streams' draws), copied where they are new."""
        wheel, loc = r.wheel_z, r.localisation._z
        held_w, held_l = self._blocks_of[i]
        if wheel._values is not held_w or loc._values is not held_l:
            width = max(len(wheel._values), len(loc._values), self.wz.shape[1])
            if width > self.wz.shape[1]:  # wider rows, the other robots' blocks kept
                old = self.wz.shape[1]
                self.wz, wz = np.zeros((len(self._ids), width)), self.wz
                self.lz, lz = np.zeros((len(self._ids), width)), self.lz
                self.wz[:, :old], self.lz[:, :old] = wz, lz
            self.wz[i, :len(wheel._values)] = wheel._values
            self.lz[i, :len(loc._values)] = loc._values
            self._blocks_of[i] = (wheel._values, loc._values)

    def _load_paths(self) -> None:
        """Every robot's path (its points, and its segments as PurePursuit holds them)."""
        pts, segs = [], []
        for i, r in enumerate(self.ms.robots.values()):
            ctrl = r.ctrl
            self._paths_of[i] = ctrl
            self._p0pn[i] = (len(pts), 0 if ctrl is None else len(ctrl.path))
            self.ri[i, P0], self.ri[i, PN] = self._p0pn[i]
            if ctrl is None:
                continue
            pts.extend(ctrl.path)
            segs.extend(ctrl._segs)
            segs.append((0.0,) * 6)  # a path of n points has n - 1 segments
        self.pts = np.array(pts or [(0.0, 0.0)], dtype=float)
        self.segs = np.array(segs or [(0.0,) * 6], dtype=float)

    def _store(self, commands: list | None = None) -> None:
        """The arrays back into the robots (what a plain tick changes), and the brakes and
        releases the compiled loop made into their bodies' records; ``commands``: the last
        tick's where it ended an option done (its brakes and releases the Python's, after)."""
        ms, bodies = self.ms, self.ms.sim.robots
        rows, ints = self.rf.tolist(), self.ri.tolist()
        for i, (r, f, k) in enumerate(zip(ms.robots.values(), rows, ints, strict=True)):
            # Braked at the end of the run; in a tick that ends an option done, braked before
            # it where it releases (the Python's release follows), not where it brakes.
            kind = commands[i][0] if commands is not None else NO_COMMAND
            braked = k[BRAKED] if kind not in (BRAKE, RELEASE) else kind == RELEASE
            rb = bodies[r.rid]
            if braked:
                held = (f[BRAKE_L], f[BRAKE_R])
                if rb.brake != held:  # braked in the run: PlantSim.hold's records of it
                    rb.brake, rb.read_step = held, -1
            elif rb.brake is not None:
                rb.brake = None
            r.last_xy, r.yaw, r.distance_m = (f[LX], f[LY]), f[YAW], f[DIST]
            r.dose.dose_gy, r.dose._last_rate = f[DOSE], f[RATE]
            r.battery.drawn_j = f[DRAWN]
            r.inspect_left_s = f[INSPECT_LEFT]
            r.stall_ref, r.stall_t = (f[SRX], f[SRY]), f[STALL_T]
            r.best_left_m, r.progress_t = f[BEST_LEFT], f[PROGRESS_T]
            w = f[WAIT_SINCE]
            r.wait_since = None if w != w else w
            r.v_cmd = f[V_CMD]
            if r.ctrl is not None:
                r.ctrl.seg = k[SEG]
            if k[ARRIVED]:  # MissionSim._arrive, and the inspection begun
                r.arrive_t, r.arrive_j, r.arrive_dose = f[ARRIVE_T], f[ARRIVE_J], f[ARRIVE_DOSE]
                r.phase, r.next_dwell_factor = Phase.INSPECT, None
            r.wheel_z._i = k[WZ]
            loc = r.localisation
            loc._z._i = k[LZ]
            loc._e[0], loc._e[1], loc._e[2] = f[E_X], f[E_Y], f[E_YAW]
        ms.rules._docked_now = dict(zip(self._ids, self.docked.tolist(), strict=True))
