"""PettingZoo ``ParallelEnv`` view of one environment of a batched env (Gymnasium spaces).

``LidarParallelEnv("lidar-target", n_agents=3)`` behaves like any PettingZoo parallel env:
dict observations / actions keyed ``agent_0 … agent_{N−1}``, the shared reward given to every
agent, per-agent costs in ``infos``, ``state()`` for centralised critics. With
``safety_filter=True`` every action is first passed through the env's CBF-QP safety layer
(:meth:`~hmarl_cbf.safety.SafetyLayer.certify`), so any external policy is made safe.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .registry import make_env


class LidarParallelEnv(ParallelEnv):
    metadata = {"name": "hmarl_lidar_v0", "render_modes": ["rgb_array"]}

    def __init__(self, env_name: str = "lidar-target", safety_filter: bool = False, render_mode=None, **env_args):
        self.env = make_env(env_name, num_envs=1, **env_args)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "name": env_name}
        self.possible_agents = [f"agent_{i}" for i in range(self.env.n_agents)]
        self.agents = list(self.possible_agents)
        lim = self.env.cfg.control_limit
        self._obs_space = spaces.Box(-np.inf, np.inf, (self.env.obs_dim,), np.float32)
        self._act_space = spaces.Box(-lim, lim, (self.env.action_dim,), np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, (self.env.global_state_dim,), np.float32)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self._layer = self.env.make_safety_layer() if safety_filter else None

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _obs_dict(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        o = obs[0].cpu().numpy().astype(np.float32)
        return {a: o[i] for i, a in enumerate(self.possible_agents) if a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs = self.env.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return self._obs_dict(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions missing for {missing}")
        u = torch.as_tensor(np.stack([np.asarray(actions[a], dtype=np.float32) for a in self.possible_agents]))
        u = u.unsqueeze(0).to(self.env.device, self.env.dtype)
        qp = {}
        if self._layer is not None:
            with torch.no_grad():
                u, info = self._layer.certify(self.env.safety_inputs(), u)
            qp = {"qp_infeasible": info.infeasible[0].cpu().numpy()}
        res = self.env.step(u)
        reward = float(res.reward[0])
        cost = res.cost[0].cpu().numpy()
        truncated = bool(res.truncated[0])
        agents = list(self.agents)
        obs = self._obs_dict(res.obs)
        rewards = {a: reward for a in agents}
        terminations = {a: False for a in agents}
        truncations = {a: truncated for a in agents}
        infos = {a: {"cost": cost[i], **{k: bool(v[i]) for k, v in qp.items()}}
                 for i, a in enumerate(self.possible_agents) if a in agents}
        if truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return self.env.global_state()[0].cpu().numpy().astype(np.float32)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import matplotlib.pyplot as plt

        from ..report.render import env_snapshot, render_frame

        fig, ax = plt.subplots(figsize=(4, 4), dpi=80)
        render_frame(ax, env_snapshot(self.env, 0))
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return img

    def close(self):
        pass
