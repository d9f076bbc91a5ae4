"""PettingZoo ``ParallelEnv`` view of any registered env (one env of the batch; Gymnasium spaces).

``make_parallel_env("lidar-target", n_agents=3)`` or ``make_parallel_env("metadrive-merging")``
behaves like any PettingZoo parallel env, so outside MARL libraries run on our scenarios:

- **Agents are slots.** ``agent_0 … agent_{N−1}`` are the env's agent slots, all present from
  ``reset`` to the end of the episode (PettingZoo forbids reviving an agent). On MetaDrive a
  slot holds one vehicle after another (MetaDrive respawns vehicles until its horizon):
  the last entry of every observation is the slot's *alive* flag (1: a vehicle drives in it;
  0: empty, its other entries are zeros and its action is ignored), and ``infos[agent]`` says
  ``respawned`` (a new vehicle took the slot this step) and holds ``finished``: how the
  slot's previous vehicle ended (``result``, ``cause``, ...; ``None`` if none did).
- **Actions** are the env's controls (LiDAR suite: the agents' accelerations or turn rate and
  acceleration, within ``±control_limit``; MetaDrive: steering ``tan δ`` and acceleration
  [m/s²] of the kinematic bicycle, mapped to MetaDrive's normalised action by the identified
  :class:`~hmarl_cbf.envs.metadrive.action_map.ActionMap`).
- **Rewards**: each MetaDrive vehicle's own reward; the LiDAR suite's shared team reward,
  given to every agent. ``infos[agent]["cost"]`` holds the per-agent costs (unsafe iff ≥ 0).
- The episode ends for every agent at once (``truncations``, or ``terminations`` where the
  env ends an episode by its task); ``state()`` is the global state for centralised critics.

With ``safety_filter=True`` every action first passes through the env's CBF-QP safety layer
(:meth:`~hmarl_cbf.safety.SafetyLayer.certify`): any outside policy is made safe, and
``infos[agent]["qp_infeasible"]`` says where the QP had to be relaxed. MetaDrive runs in the
calling process (``processes=False``), so the view works from any script.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .registry import get_env_entry, make_env


def make_parallel_env(name: str, safety_filter: bool = False, render_mode: str | None = None,
                      **env_args) -> ParallelView:
    """The PettingZoo view of registered env ``name`` (``env_args``: its ``--env-arg`` keys)."""
    return ParallelView(name, safety_filter=safety_filter, render_mode=render_mode, **env_args)


class ParallelView(ParallelEnv):
    """See the module docstring. ``seed`` seeds the env (and every later reset without one)."""

    metadata = {"name": "hmarl_v0", "render_modes": ["rgb_array"]}

    def __init__(self, env_name: str, safety_filter: bool = False, render_mode: str | None = None,
                 seed: int = 0, **env_args):
        if get_env_entry(env_name).suite == "metadrive":
            env_args.setdefault("processes", False)
        self.env = make_env(env_name, num_envs=1, seed=seed, **env_args)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "name": env_name}
        self.possible_agents = [f"agent_{i}" for i in range(self.env.n_agents)]
        self.agents = list(self.possible_agents)
        low, high = self.env.action_box()
        self._obs_space = spaces.Box(-np.inf, np.inf, (self.env.obs_dim + 1,), np.float32)
        self._act_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, (self.env.global_state_dim,), np.float32)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self._layer = self.env.make_safety_layer() if safety_filter else None

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _obs_dict(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        alive = self.env.alive[0].cpu().numpy().astype(np.float32)
        o = np.concatenate([obs[0].cpu().numpy().astype(np.float32), alive[:, None]], -1)
        return {a: o[i] for i, a in enumerate(self.possible_agents) if a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs = self.env.reset(seed=seed)
        self.agents = list(self.possible_agents)
        respawned = self.env.respawned[0].cpu().numpy()
        return self._obs_dict(obs), {a: {"respawned": bool(respawned[i]), "finished": None}
                                     for i, a in enumerate(self.agents)}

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
        per_agent = res.info.get("agent_reward") if res.info else None
        reward = (per_agent[0].cpu().numpy() if per_agent is not None
                  else np.full(self.env.n_agents, float(res.reward[0])))
        cost = res.cost[0].cpu().numpy()
        truncated, done = bool(res.truncated[0]), bool(res.done[0])
        finished = {r["slot"]: r for r in (res.info.get("finished") or [[]])[0]} if res.info else {}
        respawned = self.env.respawned[0].cpu().numpy()
        agents = list(self.agents)
        obs = self._obs_dict(res.obs)
        rewards = {a: float(reward[i]) for i, a in enumerate(self.possible_agents) if a in agents}
        terminations = {a: done and not truncated for a in agents}
        truncations = {a: truncated for a in agents}
        infos = {a: {"cost": cost[i], "respawned": bool(respawned[i]), "finished": finished.get(i),
                     **{k: bool(v[i]) for k, v in qp.items()}}
                 for i, a in enumerate(self.possible_agents) if a in agents}
        if done or truncated:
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
        self.env.close()
