"""The two agent models of the LiDAR suite: double integrator and DGPPO's bicycle.

Each mixin gives :class:`~hmarl_cbf.envs.lidar.base.LidarEnv` its state layout, Euler step
(exactly DGPPO's, including the clipping), control-affine model for the safety layer,
velocity-keeping control bounds and barrier set.
"""

from __future__ import annotations

import torch

from ...safety import (
    SafetyLayer,
    agent_distance,
    bicycle_agent_distance,
    corridor,
    halfspace,
    state_tracking,
    velocity_vector_tracking_bicycle,
)
from ...safety.dynamics import DoubleIntegrator, UnicycleBicycle
from .base import LidarEnv

#: Default class-K gains of every CBF family, per agent model. The first-order gain is
#: fixed (see ``LEARNED``) and must make ``ψ₁ = ḃ + k₁b ≥ 0`` hold when a neighbour enters the
#: sensing radius R_s = 0.5 at the largest closing speed (1.41 m/s):
#: ``k₁ ≥ 2 R_s·1.41 / (R_s² − (2r)²) ≈ 6``; measured: with 2, trained policies (faster than
#: random skills) collided with feasible QPs. The bicycle keeps 1 (its rows are continuous-time).
DOUBLE_INTEGRATOR_CBF_GAIN = 6.0
BICYCLE_CBF_GAIN = 1.0
#: What the low-level policy may change: the second-order class-K gain of every HOCBF (any
#: value keeps ψ₁ ≥ 0 invariant); the first-order gain and the safety margins stay fixed,
#: since changing them between steps (or between the two agents of a pair) breaks the
#: guarantee — measured: collisions with feasible QPs during training when they were learned.
LEARNED = {"learned_orders": (1,), "learn_shape": False}


class DoubleIntegratorAgents(LidarEnv):
    """``x = [px, py, vx, vy]``, ``x' = clip(x + dt [v, gain·u])`` (positions to the arena,
    velocity components to ``±velocity_limit``)."""

    state_dim = 4

    def dynamics(self) -> DoubleIntegrator:
        """With the env's ``dt``: the distance HOCBF rows are exact for its Euler step."""
        return DoubleIntegrator(accel_gain=self.cfg.gain, u_max=self.cfg.control_limit, dt=self.cfg.dt)

    def integrate(self, states, u):
        c = self.cfg
        p = (states[..., :2] + c.dt * states[..., 2:4]).clamp(0.0, c.area_size)
        v = (states[..., 2:4] + c.dt * c.gain * u).clamp(-c.velocity_limit, c.velocity_limit)
        return torch.cat([p, v], -1)

    def initial_states(self, positions):
        return torch.cat([positions, torch.zeros_like(positions)], -1)

    def velocity(self, states):
        return states[..., 2:4]

    def rest_direction(self):
        """Towards the agent's goal."""
        d = self.agent_goals() - self.states[..., :2]
        return d / d.norm(dim=-1, keepdim=True).clamp(min=1e-6)

    def control_bounds(self):
        """``u`` such that ``|v + dt·gain·u| ≤ velocity_limit`` per component (never clipped)."""
        c = self.cfg
        v, k = self.states[..., 2:4], c.dt * c.gain
        ub = ((c.velocity_limit - v) / k).clamp(max=c.control_limit)
        lb = ((-c.velocity_limit - v) / k).clamp(min=-c.control_limit)
        return torch.minimum(lb, ub), torch.maximum(lb, ub)

    def make_safety_layer(self, cbf_gain: float = DOUBLE_INTEGRATOR_CBF_GAIN, **kwargs) -> SafetyLayer:
        """HOCBFs (relative degree 2) on agent distances (shared half-half with the neighbour),
        obstacle half-planes and the arena walls (folded into the control bounds, so the
        position is never clipped), and the velocity-vector CLF ``½‖v − v_des‖²``."""
        r, a = self.cfg.agent_radius, self.cfg.area_size
        k = {"alpha_default": cbf_gain, **LEARNED}
        barriers = [corridor("arena_x", 0, 0.0, a, as_bounds=True, **k),
                    corridor("arena_y", 1, 0.0, a, as_bounds=True, **k)]
        if self.k_safe:
            barriers.append(agent_distance("agents", 2 * r, share=0.5, **k))
        if self.cfg.n_obstacles:
            barriers.append(halfspace("obstacles", r, **k))
        return SafetyLayer(self.dynamics(), barriers, [state_tracking("velocity", (2, 3))], **kwargs)


class BicycleAgents(LidarEnv):
    """DGPPO's bicycle ``x = [px, py, cosθ, sinθ, v]``: ``p' = p + dt v [cosθ, sinθ]``,
    ``θ' = θ + dt·gain·v·u0``, ``v' = clip(v + dt·gain·u1, ±velocity_limit)``."""

    state_dim = 5

    def dynamics(self) -> UnicycleBicycle:
        c = self.cfg
        return UnicycleBicycle(turn_gain=c.gain, accel_gain=c.gain, u_max=c.control_limit)

    def integrate(self, states, u):
        c = self.cfg
        theta = torch.atan2(states[..., 3], states[..., 2])
        v = states[..., 4]
        theta_next = theta + c.dt * c.gain * v * u[..., 0]
        px = (states[..., 0] + c.dt * v * torch.cos(theta)).clamp(0.0, c.area_size)
        py = (states[..., 1] + c.dt * v * torch.sin(theta)).clamp(0.0, c.area_size)
        v_next = (v + c.dt * c.gain * u[..., 1]).clamp(-c.velocity_limit, c.velocity_limit)
        return torch.stack([px, py, torch.cos(theta_next), torch.sin(theta_next), v_next], -1)

    def initial_states(self, positions):
        theta = self._rand(*positions.shape[:2]) * 2 * torch.pi
        return torch.cat([positions, torch.cos(theta)[..., None], torch.sin(theta)[..., None],
                          torch.zeros_like(theta)[..., None]], -1)

    def velocity(self, states):
        return states[..., 4:5] * states[..., 2:4]

    def headings(self):
        return torch.atan2(self.states[..., 3], self.states[..., 2])

    def rest_direction(self):
        """The heading (a bicycle cannot start sideways)."""
        return self.states[..., 2:4]

    def control_bounds(self):
        """Steering within ``±control_limit``; acceleration such that ``|v'| ≤ velocity_limit``."""
        c = self.cfg
        v, k = self.states[..., 4], c.dt * c.gain
        ub1 = ((c.velocity_limit - v) / k).clamp(max=c.control_limit)
        lb1 = ((-c.velocity_limit - v) / k).clamp(min=-c.control_limit)
        full = torch.full_like(v, c.control_limit)
        return (torch.stack([-full, torch.minimum(lb1, ub1)], -1),
                torch.stack([full, torch.maximum(lb1, ub1)], -1))

    def make_safety_layer(self, cbf_gain: float = BICYCLE_CBF_GAIN, **kwargs) -> SafetyLayer:
        """HOCBFs on agent distances (neighbours coast along their heading) and obstacle
        half-planes, in closed form for the bicycle model; the velocity-vector CLF
        ``½‖v[cosθ, sinθ] − v_des‖²`` (paper: one CLF tracks speed and heading). The arena
        walls are HOCBF rows too, masked beyond ``comm_radius`` like obstacles."""
        r, a = self.cfg.agent_radius, self.cfg.area_size
        k = {"alpha_default": cbf_gain, **LEARNED}
        barriers = [corridor("arena_x", 0, 0.0, a, **k), corridor("arena_y", 1, 0.0, a, **k)]
        if self.k_safe:
            barriers.append(bicycle_agent_distance("agents", 2 * r, share=0.5, **k))
        if self.cfg.n_obstacles:
            barriers.append(halfspace("obstacles", r, **k))
        return SafetyLayer(self.dynamics(), barriers, [velocity_vector_tracking_bicycle("velocity")], **kwargs)
