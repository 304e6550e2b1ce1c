"""How uncertain differential-drive odometry is: first-order error propagation.

Each wheel's travel increment ds is taken to have variance k |ds| (k_left, k_right in m:
non-systematic error, uncorrelated between wheels and ticks; Wang 1988, Siegwart &
Nourbakhsh's "Introduction to Autonomous Mobile Robots", section 5.2.4). Per step, with
the mid heading m = theta + dtheta / 2 and ds = (ds_R + ds_L) / 2:

    Sigma' = F Sigma F^T + G diag(k_R |ds_R|, k_L |ds_L|) G^T,
    F = [[1, 0, -ds sin m], [0, 1, ds cos m], [0, 0, 1]],
    G = d(x, y, theta) / d(ds_R, ds_L)
      = [[cos m / 2 - ds sin m / (2b), cos m / 2 + ds sin m / (2b)],
         [sin m / 2 + ds cos m / (2b), sin m / 2 - ds cos m / (2b)],
         [1 / b, -1 / b]].

The twist (v, omega) of the step has var(v) = (q_R + q_L) / (4 dt^2), var(omega) =
(q_R + q_L) / (b^2 dt^2), cov = (q_R - q_L) / (2 b dt^2), with q = k |ds|. Plain floats:
this runs every tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

# The six entries of a symmetric 3x3 (x, y, theta) covariance, in this order.
POSE_ENTRIES = ("xx", "xy", "xt", "yy", "yt", "tt")


@dataclass
class PoseCovariance:
    k_left: float  # m: var(ds_L) = k_left * |ds_L|
    k_right: float
    separation: float  # m, b
    pose: list[float] = field(default_factory=lambda: [0.0] * 6)  # POSE_ENTRIES
    twist: tuple[float, float, float] = (0.0, 0.0, 0.0)  # var(v), cov(v, omega), var(omega) of the last step

    def reset(self) -> None:
        """Certain again: the pose was set."""
        self.pose = [0.0] * 6
        self.twist = (0.0, 0.0, 0.0)

    def update(self, theta: float, ds_left: float, ds_right: float, dt: float) -> None:
        """One step from heading `theta` (before it) by the wheels' travel (m) in `dt` s."""
        if self.k_left == 0.0 and self.k_right == 0.0:
            return  # an ideal robot's odometry is certain: nothing to propagate
        b = self.separation
        q_left, q_right = self.k_left * abs(ds_left), self.k_right * abs(ds_right)
        ds = (ds_right + ds_left) / 2.0
        mid = theta + (ds_right - ds_left) / (2.0 * b)
        c, s = math.cos(mid), math.sin(mid)
        a, e = -ds * s, ds * c  # F's column for theta
        xx, xy, xt, yy, yt, tt = self.pose
        # F Sigma F^T
        xx, xy, yy = xx + 2 * a * xt + a * a * tt, xy + a * yt + e * xt + a * e * tt, yy + 2 * e * yt + e * e * tt
        xt, yt = xt + a * tt, yt + e * tt
        # + G Q G^T, one wheel at a time
        for q, gx, gy, gt in ((q_right, c / 2 - ds * s / (2 * b), s / 2 + ds * c / (2 * b), 1.0 / b),
                              (q_left, c / 2 + ds * s / (2 * b), s / 2 - ds * c / (2 * b), -1.0 / b)):
            xx += q * gx * gx
            xy += q * gx * gy
            xt += q * gx * gt
            yy += q * gy * gy
            yt += q * gy * gt
            tt += q * gt * gt
        self.pose = [xx, xy, xt, yy, yt, tt]
        if dt > 0.0:
            self.twist = ((q_right + q_left) / (4 * dt * dt), (q_right - q_left) / (2 * b * dt * dt),
                          (q_right + q_left) / (b * b * dt * dt))

    def matrix(self) -> list[list[float]]:
        xx, xy, xt, yy, yt, tt = self.pose
        return [[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]]


def pose_covariance_6x6(pose: list[float]) -> list[float]:
    """A 3x3 (x, y, theta) covariance as nav_msgs/Odometry's 36 row-major entries over
    (x, y, z, roll, pitch, yaw); the planar robot leaves z, roll and pitch at zero."""
    xx, xy, xt, yy, yt, tt = pose
    full = [0.0] * 36
    for (row, col), value in (((0, 0), xx), ((0, 1), xy), ((0, 5), xt), ((1, 1), yy), ((1, 5), yt), ((5, 5), tt)):
        full[row * 6 + col] = full[col * 6 + row] = value
    return full


def twist_covariance_6x6(twist: tuple[float, float, float]) -> list[float]:
    """(var v, cov(v, omega), var omega) as the 36 entries over (vx, vy, vz, wx, wy, wz)."""
    vv, vw, ww = twist
    full = [0.0] * 36
    for (row, col), value in (((0, 0), vv), ((0, 5), vw), ((5, 5), ww)):
        full[row * 6 + col] = full[col * 6 + row] = value
    return full
