"""Control-affine dynamics models ``ẋ = f(x) + g(x) u`` used by the CBF/CLF constraints.

Every model works on any leading batch shape: ``x [..., state_dim]``, ``u [..., control_dim]``,
``f(x) [..., state_dim]``, ``g(x) [..., state_dim, control_dim]``. Time is in seconds.
Models also give default control bounds and an emergency fallback control (used only when
even the relaxed safety QP cannot be solved).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import compiled as kernels


class ControlAffineDynamics:
    """Base class: subclasses define :meth:`f`, :meth:`g`, sizes and control bounds."""

    state_dim: int
    control_dim: int

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``[..., state_dim]``."""
        raise NotImplementedError

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Control matrix ``[..., state_dim, control_dim]``."""
        raise NotImplementedError

    def control_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(u_lb, u_ub)`` each ``[control_dim]``."""
        raise NotImplementedError

    def fallback_control(self, x: torch.Tensor) -> torch.Tensor:
        """Emergency control ``[..., control_dim]`` (braking), within the control bounds."""
        raise NotImplementedError

    def compiled_f_g(self):
        """Optional numpy ``x [A, nx] -> (f [A, nx], g [A, nx, nu])`` for rollouts (see
        :mod:`.compiled`); ``None``: the model has none (its CLF rows stay in torch)."""
        return None

    def xdot(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f(x) + g(x) u`` ``[..., state_dim]``."""
        return self.f(x) + (self.g(x) @ u.unsqueeze(-1)).squeeze(-1)

    def check_state(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.state_dim:
            raise ValueError(
                f"{type(self).__name__} expects states [..., {self.state_dim}], got {tuple(x.shape)}"
            )


@dataclass
class DoubleIntegrator(ControlAffineDynamics):
    """Planar double integrator ``x = [px, py, vx, vy]``, ``v̇ = accel_gain · u``.

    DGPPO's LiDAR envs integrate ``v += dt · 10 · a`` with ``a ∈ [-1, 1]²``: ``accel_gain = 10``.
    ``dt > 0`` makes the closed-form distance HOCBF rows exact for the Euler-discretised system
    (``p' = p + dt v``, ``v' = v + dt g u``) instead of the continuous-time one (see
    :mod:`hmarl_cbf.safety.barriers`); ``0`` means continuous time.
    """

    accel_gain: float = 10.0
    u_max: float = 1.0
    dt: float = 0.0
    state_dim: int = 4
    control_dim: int = 2

    def f(self, x):
        self.check_state(x)
        return torch.cat([x[..., 2:4], torch.zeros_like(x[..., 2:4])], dim=-1)

    def g(self, x):
        self.check_state(x)
        g = x.new_zeros(*x.shape[:-1], 4, 2)
        g[..., 2, 0] = self.accel_gain
        g[..., 3, 1] = self.accel_gain
        return g

    def compiled_f_g(self):
        gain = float(self.accel_gain)
        return lambda x: kernels.double_integrator_f_g(x, gain)

    def control_bounds(self):
        return torch.full((2,), -self.u_max), torch.full((2,), self.u_max)

    def fallback_control(self, x):
        # brake: decelerate along the current velocity, as hard as the bounds allow
        v = x[..., 2:4]
        return (-v / (v.norm(dim=-1, keepdim=True) + 1e-9) * self.u_max).clamp(-self.u_max, self.u_max)


@dataclass
class UnicycleBicycle(ControlAffineDynamics):
    """DGPPO's bicycle: ``x = [px, py, cosθ, sinθ, v]``, ``θ̇ = k·v·u0``, ``v̇ = k·u1``.

    With ``k = turn_gain = accel_gain = 10`` and ``u ∈ [-1, 1]²`` as in DGPPO's LidarBicycleTarget.
    """

    turn_gain: float = 10.0
    accel_gain: float = 10.0
    u_max: float = 1.0
    state_dim: int = 5
    control_dim: int = 2

    def f(self, x):
        self.check_state(x)
        c, s, v = x[..., 2], x[..., 3], x[..., 4]
        z = torch.zeros_like(v)
        return torch.stack([v * c, v * s, z, z, z], dim=-1)

    def g(self, x):
        self.check_state(x)
        c, s, v = x[..., 2], x[..., 3], x[..., 4]
        g = x.new_zeros(*x.shape[:-1], 5, 2)
        g[..., 2, 0] = -self.turn_gain * v * s
        g[..., 3, 0] = self.turn_gain * v * c
        g[..., 4, 1] = self.accel_gain
        return g

    def compiled_f_g(self):
        tg, ag = float(self.turn_gain), float(self.accel_gain)
        return lambda x: kernels.bicycle_f_g(x, tg, ag)

    def control_bounds(self):
        return torch.full((2,), -self.u_max), torch.full((2,), self.u_max)

    def fallback_control(self, x):
        v = x[..., 4]
        brake = -torch.sign(v) * self.u_max
        return torch.stack([torch.zeros_like(v), brake], dim=-1)


@dataclass
class FrenetBicycle(ControlAffineDynamics):
    """Kinematic bicycle in a lane's Frenet frame (paper eq. ``VehicleDynamics``).

    State ``x = [p, d, ψ, v, κ]``: arc length [m], lateral offset [m], heading relative to the
    lane [rad], speed [m/s] and the lane curvature at ``p`` [1/m] (held constant over a step).
    Control ``u = [ω, a]`` with ``ω = tan δ`` (δ the steering angle) and ``a`` [m/s²], which
    makes the model control-affine: ``ṗ = v cosψ / (1 − dκ)``, ``ḋ = v sinψ``,
    ``ψ̇ = v ω / L − κ ṗ``, ``v̇ = a``.
    """

    wheelbase: float = 2.5
    max_steer: float = 0.6981  # 40°, MetaDrive's max_steering
    max_accel: float = 3.0
    max_brake: float = 6.0
    fallback_time: float = 0.5  # [s], the emergency control's return to the lane heading
    state_dim: int = 5
    control_dim: int = 2

    def f(self, x):
        self.check_state(x)
        d, psi, v, kappa = x[..., 1], x[..., 2], x[..., 3], x[..., 4]
        p_dot = v * torch.cos(psi) / (1.0 - d * kappa)
        z = torch.zeros_like(v)
        return torch.stack([p_dot, v * torch.sin(psi), -kappa * p_dot, z, z], dim=-1)

    def g(self, x):
        self.check_state(x)
        v = x[..., 3]
        g = x.new_zeros(*x.shape[:-1], 5, 2)
        g[..., 2, 0] = v / self.wheelbase
        g[..., 3, 1] = 1.0
        return g

    def compiled_f_g(self):
        wheelbase = float(self.wheelbase)
        return lambda x: kernels.frenet_f_g(x, wheelbase)

    def control_bounds(self):
        w = torch.tan(torch.tensor(self.max_steer)).item()
        return torch.tensor([-w, -self.max_brake]), torch.tensor([w, self.max_accel])

    def lane_following_steer(self, x):
        """``[...]`` the steering ``ω = L κ cos ψ / (1 − dκ)`` that keeps ``ψ̇ = 0``: it turns
        with the lane, at the vehicle's offset from it (``x`` a tensor or a numpy array)."""
        d, psi, kappa = x[..., 1], x[..., 2], x[..., 4]
        cos = torch.cos if isinstance(x, torch.Tensor) else np.cos
        return self.wheelbase * kappa * cos(psi) / (1.0 - d * kappa)

    def fallback_control(self, x):
        """Brake as hard as allowed and turn back to the lane's heading, ``ψ̇ = −ψ / τ`` with
        ``τ =`` :attr:`fallback_time` (speeds under 1 m/s count as 1): steering with the lane
        (:meth:`lane_following_steer`) plus a turn against the heading error, so a vehicle
        braking in a curve does not run straight off it, nor one braking half-way through a
        lane change on across the next line. The layer clips it to the steering bound."""
        v = x[..., 3].clamp(min=1.0)
        omega = self.lane_following_steer(x) - x[..., 2] * self.wheelbase / (self.fallback_time * v)
        return torch.stack([omega, torch.full_like(omega, -self.max_brake)], dim=-1)

    @staticmethod
    def steering_angle(u: torch.Tensor) -> torch.Tensor:
        """Steering angle δ [rad] ``[...]`` of controls ``u [..., 2]``."""
        return torch.atan(u[..., 0])
