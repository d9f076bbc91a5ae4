"""HMARL-CBF, on-policy (paper Algorithm 1): MAPPO over skills, PPO over QP parameters.

The high level is a shared skill actor ``π_H(z | o_i)`` (decentralised, masked) with a
centralised critic ``V_H(s, o_i)``, trained with PPO on the semi-Markov decisions
(:func:`~hmarl_cbf.algos.smdp.smdp_gae`). The low level is a shared Gaussian over the
unconstrained QP parameters ``Γ_ν(o, z)`` with a critic ``V_L``, trained with PPO on the
revised reward ``λ A_H / N + (1 − λ) r_L`` (eq. ``revised_low_reward``); the safety layer
maps its samples to certified controls. How the low level learns is the config's
``low_level_gradient``: ``score`` (PPO's action is the sampled QP parameters, the QP is part of
the env, no gradient through it) or ``through_qp`` (a Gaussian over controls centred on the
QP's solution, learned through the QP's KKT backward: :mod:`.through_qp`). Both levels are
updated alternately from the same collected data.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import TrainConfig
from ..networks import QPParameterActor, SkillActor, ValueNet, gaussian_sample
from ..safety import SafetyInputs
from . import through_qp
from .base import HierarchicalAgent
from .ppo import ReturnNormalizer, clipped_policy_loss, normalize, value_loss
from .smdp import gae, high_level_targets


class HMARLCBF(HierarchicalAgent):
    """Networks, optimisers and the update of both levels.

    Args:
        obs_dim, state_dim: env observation / global-state sizes.
        n_skills: size of the skill set; t_max: the skills' timeout (for the elapsed feature).
        spec: the safety layer's :class:`~hmarl_cbf.safety.QPParameterSpec`.
        target_dim: size of the skills' CLF target.
        cfg: the run's :class:`~hmarl_cbf.config.TrainConfig`.
        n_agents: agent slots per env (unused: every network is shared and per agent).
    """

    name = "hmarl-cbf"
    actor_prefixes = ("skill_actor.", "qp_actor.")
    #: whether the update trains the skill actor (the uniform-high ablation does not)
    learns_skills = True

    def __init__(self, obs_dim: int, state_dim: int, n_skills: int, t_max: int, spec, target_dim: int,
                 cfg: TrainConfig, n_agents: int | None = None):
        super().__init__(n_skills, t_max)
        h = cfg.network.hidden
        self.cfg, self.spec = cfg, spec
        self.low_obs_dim = obs_dim + n_skills + target_dim + 1
        self.skill_actor = SkillActor(obs_dim, n_skills, h)
        self.grouping = cfg.grouping.enabled
        self.high_critic = ValueNet(2 * obs_dim if self.grouping else state_dim + obs_dim, h)
        raw_default = spec.unsquash(spec.default(torch.float32))
        self.qp_actor = QPParameterActor(self.low_obs_dim, spec.dim, h, raw_default, cfg.network.init_log_std)
        self.low_critic = ValueNet(self.low_obs_dim, h)
        self.high_value_norm = ReturnNormalizer(cfg.ppo.value_norm)
        self.low_value_norm = ReturnNormalizer(cfg.ppo.value_norm)
        self.low_level_gradient = cfg.low_level_gradient
        # low_level=fixed: every QP parameter at the top of its box, nothing learned below
        self.fixed_phi = spec.phi_max if cfg.low_level == "fixed" else None
        self.learns_low = not (cfg.freeze_low_level or self.fixed_phi is not None)
        # one parameter group per network, each gradient-clipped on its own (their flattened order
        # is that of the single group before, so older checkpoints' optimisers can be regrouped)
        high_groups = [{"params": list(self.skill_actor.parameters())}, {"params": list(self.high_critic.parameters())}]
        low_groups = [{"params": list(self.qp_actor.parameters())}, {"params": list(self.low_critic.parameters())}]
        if self.low_level_gradient == "through_qp":  # the control Gaussian's std (the QP parameters' is unused)
            self.control_log_std = nn.Parameter(torch.full((spec.size("H"),), float(cfg.network.init_log_std)))
            low_groups.append({"params": [self.control_log_std]})
        self.opt_high = torch.optim.Adam(high_groups, lr=cfg.ppo.lr_high, eps=1e-5)
        self.opt_low = torch.optim.Adam(low_groups, lr=cfg.ppo.lr_low, eps=1e-5)

    # ------------------------------------------------------------------ acting
    def high_critic_input(self, obs: torch.Tensor, state: torch.Tensor, members: torch.Tensor | None = None):
        """``[B, N, ·]``: the global state and the agent's observation (MAPPO's agent-specific
        state), or with grouping (``members [B, N, N]``) the agent's and its group's mean observation."""
        if self.grouping:
            return torch.cat([obs, self.group_mean_obs(obs, members)], -1)
        return torch.cat([state.unsqueeze(1).expand(-1, obs.shape[1], -1), obs], -1)

    def select_skills(self, obs, available, deterministic: bool = False, generator=None):
        """``(skill [B, N], log π [B, N])``."""
        dist = self.skill_actor.dist(obs, available)
        if deterministic:
            z = dist.probs.argmax(-1)
        else:
            u = torch.rand(dist.probs.shape[:-1] + (1,), generator=generator, device=obs.device)
            z = (dist.probs.cumsum(-1) < u).sum(-1).clamp(max=self.n_skills - 1)
        return z, dist.log_prob(z)

    def sample_qp_parameters(self, low_obs, deterministic: bool = False, generator=None):
        """``(φ [B, N, dim], raw, log π)``; ``φ = spec.squash(raw)`` (``through_qp``: the mean, its
        exploration is in the controls, :meth:`act_low`; ``low_level=fixed``: ``φ_max``, log π 0)."""
        if self.fixed_phi is not None:
            phi = self.qp_parameters_mean(low_obs)
            return phi, self.spec.unsquash(phi), torch.zeros(phi.shape[:-1], dtype=phi.dtype, device=phi.device)
        dist = self.qp_actor.dist(low_obs)
        if deterministic or self.low_level_gradient == "through_qp":
            raw = dist.mean
        else:
            raw = gaussian_sample(dist, generator)
        return self.spec.squash(raw), raw, dist.log_prob(raw).sum(-1)

    def qp_parameters_mean(self, low_obs: torch.Tensor) -> torch.Tensor:
        """``φ [..., dim]`` at the Gaussian's mean (differentiable; ``low_level=fixed``: ``φ_max``)."""
        if self.fixed_phi is not None:
            return low_obs.new_full(low_obs.shape[:-1] + (self.spec.dim,), self.fixed_phi)
        return self.spec.squash(self.qp_actor.net(low_obs))

    def act_low(self, low_obs, inputs, layer, generator=None):
        """One exploring low-level step: ``(u, SafetyInfo, action, log π)``; ``through_qp``: the
        action is a control sample around the QP's solution, ``u`` its certification."""
        if self.low_level_gradient != "through_qp":
            return super().act_low(low_obs, inputs, layer, generator)
        return through_qp.explore(layer, inputs, self.qp_parameters_mean(low_obs), self.control_log_std, generator)

    def _skill_dist_terms(self, mb: dict):
        """``(log π(skill), mean entropy)`` of a high-level minibatch under the current skill actor."""
        dist = self.skill_actor.dist(mb["obs"], mb["available"])
        return dist.log_prob(mb["action"]), dist.entropy().mean()

    def _low_dist_terms(self, mb: dict):
        """``(log π(action), mean entropy)`` of a low-level minibatch under the current networks."""
        if self.low_level_gradient != "through_qp":
            dist = self.qp_actor.dist(mb["obs"])
            return dist.log_prob(mb["action"]).sum(-1), dist.entropy().sum(-1).mean()
        inputs, layer = mb["inputs"], self.safety_layer
        phi = self.qp_parameters_mean(mb["obs"]).unsqueeze(1)  # [M, 1, dim]: one QP per agent-step
        logp = through_qp.log_prob(layer, inputs, phi, mb["action"].unsqueeze(1), self.control_log_std)
        return logp.squeeze(1).to(mb["obs"]), through_qp.entropy(layer, inputs, self.control_log_std).mean()

    def set_progress(self, env_steps: int) -> None:
        """Learning rates for ``ppo.anneal_lr`` (linear decay over ``total_env_steps``)."""
        c = self.cfg.ppo
        if c.anneal_lr:
            frac = max(0.0, 1.0 - env_steps / self.cfg.total_env_steps)
            for opt, lr in ((self.opt_high, c.lr_high), (self.opt_low, c.lr_low)):
                for group in opt.param_groups:
                    group["lr"] = lr * frac

    # ------------------------------------------------------------------ training data
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Optimisers by checkpoint key."""
        return {"opt_high": self.opt_high, "opt_low": self.opt_low}

    def make_batch(self, steps: dict[str, torch.Tensor]):
        """Per-step tensors of :func:`~hmarl_cbf.rollout.collector.rollout_steps` -> ``(batch,
        stats, intermediates)``. ``batch`` holds flat tensors: ``hl_obs, hl_available,
        hl_action, hl_logp, hl_adv, hl_ret, hl_critic_in`` (one per decision of a live agent) and
        ``ll_obs, ll_action, ll_logp, ll_adv, ll_ret`` (one per live agent-step)."""
        rc, pc = self.cfg.reward, self.cfg.ppo
        S = steps
        T, B, N = S["r_h"].shape
        with torch.no_grad():
            members = S["members"].unsqueeze(0).expand(T, -1, -1, -1).reshape(T * B, N, N)
            crit = self.high_critic_input(S["obs"].reshape(T * B, N, -1), S["state"].reshape(T * B, -1), members)
            crit = crit.reshape(T, B, N, -1)
            v_h = self.high_value_norm.denormalize(self.high_critic(crit))
            v_l = self.low_value_norm.denormalize(self.low_critic(S["low_obs"]))
            final_crit = self.high_critic_input(S["final_obs"], S["final_state"], S["members"])
            last_h = self.high_value_norm.denormalize(self.high_critic(final_crit))
            last_l = self.low_value_norm.denormalize(self.low_critic(S["final_low_obs"]))
        h, stats = high_level_targets(S, v_h, last_h, pc.gamma, pc.gae_lambda, rc.revised_lambda)
        adv_l, ret_l = gae(h["r_rev"], v_l, last_l, pc.gamma, pc.gae_lambda, h["terminal"])
        live = S["alive"]  # empty slots (between a vehicle's end and the next spawn) are not trained on
        d = S["decide"] & live
        batch = {
            "hl_obs": S["obs"][d], "hl_available": S["avail"][d], "hl_action": S["z"][d], "hl_logp": S["logp_z"][d],
            "hl_adv": h["adv_h"][d], "hl_ret": h["ret_h"][d], "hl_critic_in": crit[d],
            "ll_obs": S["low_obs"][live], "ll_action": S["raw"][live],
            "ll_logp": S["logp_phi"][live], "ll_adv": adv_l[live], "ll_ret": ret_l[live],
        }
        if self.stores_qp_inputs:  # [M, 1, ...]: one QP per live agent-step
            batch["ll_inputs"] = S["qp_inputs"].map(lambda t: t[live].unsqueeze(1))
        return batch, stats, {"hl_adv": h["adv_h"], "seg_adv": h["seg_adv"], "r_rev": h["r_rev"]}

    # ------------------------------------------------------------------ update
    def update(self, batch: dict[str, torch.Tensor], generator: torch.Generator) -> dict[str, float]:
        """One PPO update of each level from one iteration's data (flat tensors, see the collector).
        The critics learn the returns in the units of their :class:`~.ppo.ReturnNormalizer` (updated
        with this batch's returns first); actor and critic are gradient-clipped separately."""
        c = self.cfg.ppo
        stats: dict[str, float] = {}
        hl = {k[3:]: v for k, v in batch.items() if k.startswith("hl_")}
        ll = {k[3:]: v for k, v in batch.items() if k.startswith("ll_")}
        hl["adv"] = normalize(hl["adv"])
        ll["adv"] = normalize(ll["adv"])
        levels = (("high", hl, self.opt_high, self.high_value_norm), ("low", ll, self.opt_low, self.low_value_norm))
        levels = levels if self.learns_low else levels[:1]  # freeze_low_level: only the high level learns
        no_loss = torch.zeros(())
        for level, data, opt, value_norm in levels:
            value_norm.update(data["ret"])
            n = data["adv"].shape[0]
            acc: dict[str, float] = {}
            count = 0
            for _ in range(c.epochs):
                perm = torch.randperm(n, generator=generator)
                for idx in perm.chunk(c.minibatches):
                    mb = {k: v.map(lambda t: t[idx]) if isinstance(v, SafetyInputs) else v[idx]  # noqa: B023
                          for k, v in data.items()}
                    if level == "high":
                        v, ent_w = self.high_critic(mb["critic_in"]), c.entropy_high
                        terms = self._skill_dist_terms(mb) if self.learns_skills else None
                    else:
                        v, ent_w = self.low_critic(mb["obs"]), c.entropy_low
                        terms = self._low_dist_terms(mb)
                    if terms is None:  # only the critic learns
                        pi_loss = clipped = entropy = no_loss
                    else:
                        logp, entropy = terms
                        pi_loss, clipped = clipped_policy_loss(logp, mb["logp"], mb["adv"], c.clip)
                    v_loss = value_loss(v, value_norm.normalize(mb["ret"]))
                    loss = pi_loss + c.value_coef * v_loss - ent_w * entropy
                    opt.zero_grad()
                    loss.backward()
                    for group in opt.param_groups:
                        nn.utils.clip_grad_norm_(group["params"], c.max_grad_norm)
                    opt.step()
                    for k, val in (("policy_loss", pi_loss), ("value_loss", v_loss), ("entropy", entropy),
                                   ("clip_fraction", clipped)):
                        acc[k] = acc.get(k, 0.0) + float(val.detach())
                    count += 1
            stats.update({f"losses/{level}_{k}": v / max(count, 1) for k, v in acc.items()})
        log_std = self.control_log_std if self.low_level_gradient == "through_qp" else self.qp_actor.log_std
        stats["losses/low_log_std"] = float(log_std.detach().mean())
        return stats
