"""From the QP's controls to MetaDrive's normalized action, identified from the simulator.

The safety layer plans with the kinematic bicycle (paper eq. ``VehicleDynamics``): controls
``u = (ω, a)`` with ``ω = tan δ`` (δ the steering angle) and longitudinal acceleration ``a``
[m/s²]; yaw rate ``ψ̇ = v ω / L``. MetaDrive takes ``[steering, throttle] ∈ [−1, 1]²``.
Measured on MetaDrive 0.4.3's ``static_default`` vehicle (``python -m
hmarl_cbf.envs.metadrive.identify`` re-measures it; ``tests/envs/test_metadrive.py`` checks it):

- throttle ``> 0``: ``a = 2.909·throttle`` at every speed below the 80 km/h cap (800 N per wheel
  on 1100 kg, no drag); throttle ``= 0`` exactly: ``a = −0.36`` (a parking brake);
- throttle ``< 0``: ``a = 27.27·throttle`` (linear down to about ``−8 m/s²``, sub-linear beyond);
- steering: the path curvature is linear in the command, ``κ = 0.279·steering`` at low speed,
  with mild understeer ``L_eff(v) = 2.469 + 0.0064·v`` [m], so ``steering = ω L_eff(v) / (L · 40°)``;
- the kinematic model holds while the lateral acceleration ``v²κ`` stays below about 3 m/s²
  (beyond, the front axle slides and the car can spin): :meth:`ActionMap.steer_limit` bounds ``ω``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass
class ActionMap:
    """The identified map and its parameters.

    Attributes:
        max_steer: MetaDrive's ``max_steering`` [rad] (40°).
        wheelbase: ``L`` [m] of the planning model (the vehicle's axle distance).
        understeer: slope of the effective wheelbase ``L_eff = L + understeer·v`` [s].
        accel_gain: acceleration per unit throttle [m/s²].
        brake_gain: deceleration per unit brake [m/s²] (linear range).
        max_brake: strongest planned deceleration [m/s²] (inside the linear range).
        max_lateral_accel: the planning model's validity limit [m/s²].
        speed_cap: MetaDrive cuts the engine above this speed [m/s].
        rear_axle: ``l_r``, the rear axle's distance behind the body's centre [m]: in a steady
            turn of path curvature ``κ`` the centre moves at the side slip ``β`` from the body,
            ``sin β = l_r κ`` (the kinematic bicycle's; measured on MetaDrive 0.4.3 at 2–8 m/s
            and normalized steering 0.1–1.0: ``l_r`` = 1.43–1.57 m).
    """

    max_steer: float = 0.6981
    wheelbase: float = 2.4689
    understeer: float = 0.0064
    accel_gain: float = 2.909
    brake_gain: float = 27.27
    max_brake: float = 8.0
    max_lateral_accel: float = 3.0
    speed_cap: float = 22.2
    rear_axle: float = 1.48

    def to_metadrive(self, controls: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """``[N, 2]`` normalized actions of controls ``[N, 2]`` at forward speeds ``[N]`` [m/s]."""
        u = np.ascontiguousarray(controls, dtype=np.float64)
        v = np.ascontiguousarray(speed, dtype=np.float64)
        return _normalized(u, v, self.wheelbase, self.understeer, self.max_steer, self.accel_gain, self.brake_gain)

    def follow_slip(self, curvature):
        """Side slip ``β`` [rad] (course minus body) of a steady turn of path curvature
        ``curvature`` [1/m] (numpy): ``asin(l_r κ)``, clipped below 90°."""
        return np.arcsin(np.clip(self.rear_axle * np.asarray(curvature), -0.95, 0.95))

    def steer_limit(self, speed):
        """Largest ``|ω|`` at forward speed ``speed`` [m/s] (array or tensor): the steering range,
        and the lateral-acceleration limit ``v² ω / L ≤ max_lateral_accel``."""
        v = abs(speed)
        full = self.max_steer * self.wheelbase / (self.wheelbase + self.understeer * v)
        lateral = self.max_lateral_accel * self.wheelbase / (v * v + 1e-6)
        return full.minimum(lateral) if hasattr(full, "minimum") else np.minimum(full, lateral)

    def accel_limit(self, speed):
        """Largest planned acceleration [m/s²] at ``speed``: ``accel_gain`` below the speed cap, 0 at it."""
        if hasattr(speed, "lt"):
            return (speed < self.speed_cap - 0.3).to(speed.dtype) * self.accel_gain
        return np.where(np.asarray(speed) < self.speed_cap - 0.3, self.accel_gain, 0.0)


@njit(cache=True, nogil=True)
def _normalized(u, v, wheelbase, understeer, max_steer, accel_gain, brake_gain):
    """:meth:`ActionMap.to_metadrive` in one compiled loop (it runs right after MetaDrive's
    step, on cold caches, where a dozen numpy calls cost ~60 µs). Non-finite controls: NaN
    counts as 0, ±inf saturates."""
    out = np.empty((u.shape[0], 2))
    for i in range(u.shape[0]):
        w, a = u[i, 0], u[i, 1]
        w, a = (0.0 if math.isnan(w) else w), (0.0 if math.isnan(a) else a)
        steer = w * (wheelbase + understeer * max(v[i], 0.0)) / (wheelbase * max_steer)
        throttle = max(a / accel_gain, 1e-3) if a >= 0 else a / brake_gain
        out[i, 0], out[i, 1] = min(max(steer, -1.0), 1.0), min(max(throttle, -1.0), 1.0)
    return out
