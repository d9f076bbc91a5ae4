"""HMARL-CBF, off-policy (paper "Implementation Details"): QMIX over skills, SAC over QP parameters.

High level: shared per-agent skill utilities ``Q_i(o_i, c_i, ·)`` and a monotonic mixer on the
global state (with grouping: one mixer row per agent's group, on the group's mean
observation, trained on the group reward), learned from semi-Markov epoch transitions
(:mod:`~hmarl_cbf.algos.qmix`) with target networks; agents pick skills ε-greedily among
their available ones, and only when their own skill ended. ``c_i`` says whether the agent
is choosing (zeros) or continuing a running skill (its one-hot and elapsed fraction): most
epochs are decisions of *other* agents, and the value of continuing a half-done skill is
not the value of starting it anew. Low level: SAC with a
state-dependent Gaussian over the unconstrained QP parameters, twin critics on
(low-level observation, unit-scale parameters), automatic entropy tuning, on the revised
reward ``λ A_H / N + (1 − λ) r_L`` — ``A_H`` is the SMDP advantage of the running skill under
``V(s) = max Q_tot(s, ·)`` (the same estimator as the on-policy variant, with the mixer's
values in place of the critic's), computed when the episode is collected and stored.

With ``low_level_gradient = through_qp`` the critics take the certified control ``u*(φ)`` (in
unit scale) instead of the parameters, and the actor's loss differentiates
``Q(o, u*(φ(o)))`` through the QP (:mod:`.through_qp`); the low-level transitions then also
hold the QP's inputs at ``s`` and ``s'`` (``qp:*``, ``next_qp:*``).

Both levels learn from replay buffers (:class:`~hmarl_cbf.algos.replay.ReplayBuffer`) that are
checkpointed with the run, so a resumed run continues with its data.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from ..config import TrainConfig
from ..networks import MonotonicMixer, SkillQNet, SquashedGaussianQPActor, TwinQ, gaussian_sample
from ..safety import SafetyInputs
from . import through_qp
from .base import HierarchicalAgent
from .qmix import conditional_greedy, row_inputs, skill_epochs, smdp_q_targets
from .replay import ReplayBuffer
from .sac import actor_loss, alpha_loss, polyak, soft_target, unit_log_prob
from .smdp import high_level_targets


class HMARLCBFOffPolicy(HierarchicalAgent):
    """Networks, replay buffers, optimisers and the updates of both levels.

    Args: as :class:`~hmarl_cbf.algos.HMARLCBF`; ``n_agents`` (agent slots) sizes the mixer.
    """

    name = "hmarl-cbf-offpolicy"
    actor_prefixes = ("q_net.", "qp_actor.")

    def __init__(self, obs_dim: int, state_dim: int, n_skills: int, t_max: int, spec, target_dim: int,
                 cfg: TrainConfig, n_agents: int | None = None):
        super().__init__(n_skills, t_max)
        if n_agents is None:
            raise ValueError("hmarl-cbf-offpolicy needs n_agents (the mixer's input size)")
        h, oc = cfg.network.hidden, cfg.offpolicy
        self.cfg, self.spec, self.n_agents = cfg, spec, n_agents
        self.grouping = cfg.grouping.enabled
        self.low_obs_dim = obs_dim + n_skills + target_dim + 1
        self.q_net = SkillQNet(obs_dim + n_skills + 2, n_skills, h)
        self.mixer = MonotonicMixer(n_agents, obs_dim if self.grouping else state_dim, oc.mixer_embed)
        self.q_net_target, self.mixer_target = copy.deepcopy(self.q_net), copy.deepcopy(self.mixer)
        raw_default = spec.unsquash(spec.default(torch.float32))
        self.qp_actor = SquashedGaussianQPActor(self.low_obs_dim, spec.dim, h, raw_default, cfg.network.init_log_std)
        self.low_level_gradient = cfg.low_level_gradient
        nu = spec.size("H")  # the controls
        self.critic = TwinQ(self.low_obs_dim, nu if self.low_level_gradient == "through_qp" else spec.dim, h)
        self.critic_target = copy.deepcopy(self.critic)
        for target in (self.q_net_target, self.mixer_target, self.critic_target):
            target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(float(oc.init_alpha)).log())
        self.target_entropy = oc.target_entropy_per_dim * spec.dim
        self.opt_high = torch.optim.Adam([*self.q_net.parameters(), *self.mixer.parameters()], lr=oc.lr_q)
        self.opt_actor = torch.optim.Adam(self.qp_actor.parameters(), lr=oc.lr_actor)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=oc.lr_critic)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=oc.lr_alpha)
        self.replay_high, self.replay_low = ReplayBuffer(oc.buffer_high), ReplayBuffer(oc.buffer_low)
        self.epsilon = oc.eps_start

    # ------------------------------------------------------------------ acting
    def set_progress(self, env_steps: int) -> None:
        oc = self.cfg.offpolicy
        frac = min(1.0, env_steps / max(oc.eps_decay_steps, 1))
        self.epsilon = oc.eps_start + frac * (oc.eps_end - oc.eps_start)

    def utility_input(self, obs, z, elapsed, decide):
        """``[..., N, obs_dim + S + 2]``: ``[o, onehot(z), elapsed / t_max, 1]`` for an agent
        continuing skill ``z``, ``[o, 0, 0, 0]`` for one choosing now (``decide``)."""
        cont = decide.logical_not().to(obs.dtype).unsqueeze(-1)
        onehot = torch.nn.functional.one_hot(z, self.n_skills).to(obs.dtype)
        return torch.cat([obs, onehot * cont, (elapsed.to(obs.dtype) / self.t_max).unsqueeze(-1) * cont, cont], -1)

    def select_skills(self, obs, available, deterministic: bool = False, generator=None):
        """``(skill [B, N], zeros)``: greedy in ``Q_i``, or ε-greedy among the available skills."""
        choosing = torch.ones(obs.shape[:-1], dtype=torch.bool, device=obs.device)
        zero = torch.zeros(obs.shape[:-1], dtype=torch.long, device=obs.device)
        q = self.q_net(self.utility_input(obs, zero, zero, choosing)).masked_fill(~available, -torch.inf)
        z = q.argmax(-1)
        if not deterministic:
            u = torch.rand(z.shape, generator=generator, device=obs.device)
            w = available.to(obs.dtype)
            pick = torch.rand(z.shape + (1,), generator=generator, device=obs.device) * w.sum(-1, keepdim=True)
            uniform = (w.cumsum(-1) <= pick).sum(-1).clamp(max=self.n_skills - 1)  # uniform among the available
            z = torch.where(u < self.epsilon, uniform, z)
        return z, torch.zeros(z.shape, dtype=obs.dtype, device=obs.device)

    def sample_qp_parameters(self, low_obs, deterministic: bool = False, generator=None):
        """``(φ [B, N, dim], raw, log p(u))``; ``φ = spec.squash(raw)``."""
        dist = self.qp_actor.dist(low_obs)
        raw = dist.mean if deterministic else gaussian_sample(dist, generator)
        return self.spec.squash(raw), raw, unit_log_prob(dist, raw)

    # ------------------------------------------------------------------ mixing
    def _rows(self, members: torch.Tensor) -> torch.Tensor:
        """``[..., R, N]`` row membership: every agent's group, or the whole team as one row."""
        return members if self.grouping else members[..., :1, :]

    def _row_state(self, obs, state, rows):
        """``[..., R, Ds]`` the mixer's conditioning input of every row."""
        if self.grouping:
            return self.group_mean_obs(obs, rows)
        return state.unsqueeze(-2).expand(*rows.shape[:-1], state.shape[-1])

    def q_tot(self, obs, state, z, elapsed, decide, alive, members, target: bool = False):
        """``Q_tot [..., R]`` of joint skills ``z [..., N]`` (just chosen where ``decide``, else
        running for ``elapsed`` steps); ``obs [..., N, Do]``, ``state [..., Ds]``."""
        q_net, mixer = (self.q_net_target, self.mixer_target) if target else (self.q_net, self.mixer)
        q = q_net(self.utility_input(obs, z, elapsed, decide)).gather(-1, z.unsqueeze(-1)).squeeze(-1)
        rows = self._rows(members)
        x, _ = row_inputs(q, alive, rows)
        return mixer(x, self._row_state(obs, state, rows))

    def greedy_value(self, obs, state, available, decide, current, elapsed, alive, members, target: bool = False):
        """``max Q_tot [..., R]`` over the deciding agents' skills (the others keep ``current``),
        with the choice from the online utilities (double Q-learning when ``target``)."""
        q = self.q_net(self.utility_input(obs, current, elapsed, decide))
        z = conditional_greedy(q, available, decide, current)
        return self.q_tot(obs, state, z, elapsed, decide, alive, members, target=target)

    # ------------------------------------------------------------------ training data
    def make_batch(self, steps: dict[str, torch.Tensor]):
        """Per-step rollout tensors -> replay transitions ``{"high": ..., "low": ...}``.

        ``high``: one per decision epoch of an env (:func:`~hmarl_cbf.algos.qmix.skill_epochs`):
        ``obs, state, z, elapsed, decide, alive, members, ret, k`` and ``next_`` ``obs, state,
        avail, z, elapsed, decide, alive``. ``low``: one per live agent-step: ``obs, raw, reward``
        (revised), ``next_obs, done``.
        """
        pc, rc, oc = self.cfg.ppo, self.cfg.reward, self.cfg.offpolicy
        S = steps
        T, B, N = S["r_h"].shape
        rows = self._rows(S["members"])  # [B, R, N]
        R = rows.shape[1]
        r_rows = S["r_h"] if self.grouping else S["r_h"][..., :1]  # [T, B, R]
        epoch, next_t, ret, k = skill_epochs(S["decide"], S["alive"], r_rows, pc.gamma, oc.n_step_epochs)

        def shifted(name, final):  # x[t + 1] with the state after the last step at T
            return torch.cat([S[name][1:], S[final].unsqueeze(0)], 0)

        seq = {"obs": shifted("obs", "final_obs"), "state": shifted("state", "final_state"),
               "avail": shifted("avail", "final_avail"), "z": shifted("z", "final_z"),
               "elapsed": shifted("elapsed", "final_elapsed"),
               "decide": shifted("decide", "final_decide"), "alive": shifted("alive", "final_alive")}
        # index of the next epoch in the shifted sequence (x_shift[t'] = x[t' + 1])
        nxt = (next_t - 1).clamp(min=0)
        tb = epoch.nonzero(as_tuple=True)
        b_idx, n_idx = tb[1], nxt[tb]
        members_rows = rows.unsqueeze(0).expand(T, -1, -1, -1)
        high = {"obs": S["obs"][tb], "state": S["state"][tb], "z": S["z"][tb], "elapsed": S["elapsed"][tb],
                "decide": S["decide"][tb], "alive": S["alive"][tb], "members": members_rows[tb], "ret": ret[tb],
                "k": k[tb]}
        for name in ("obs", "state", "avail", "z", "elapsed", "decide", "alive"):
            high[f"next_{name}"] = seq[name][n_idx, b_idx]

        # the high-level advantage for the revised low-level reward: V(s) = max Q_tot at every step
        with torch.no_grad():
            flat = lambda x: x.reshape(T * B, *x.shape[2:])  # noqa: E731
            v = self.greedy_value(*(flat(S[n]) for n in ("obs", "state", "avail", "decide", "z", "elapsed", "alive")),
                                  flat(members_rows), target=True).reshape(T, B, R)
            v_last = self.greedy_value(*(S[f"final_{n}"] for n in ("obs", "state", "avail", "decide", "z", "elapsed",
                                                                   "alive")), rows, target=True)
        agent_row = (lambda x: x) if self.grouping else (lambda x: x.expand(*x.shape[:-1], N))
        h, stats = high_level_targets(S, agent_row(v), agent_row(v_last), pc.gamma, pc.gae_lambda, rc.revised_lambda)
        live = S["alive"]
        low = {"obs": S["low_obs"][live], "raw": S["raw"][live], "reward": h["r_rev"][live],
               "next_obs": shifted("low_obs", "final_low_obs")[live], "done": S["terminal"][live]}
        if self.stores_qp_inputs:
            low.update(self._qp_transitions(S, live))
        stats.update({"train/epochs": int(epoch.sum()), "charts/epsilon": self.epsilon})
        return {"high": high, "low": low}, stats, {"epoch": epoch, "hl_adv": h["adv_h"], "seg_adv": h["seg_adv"],
                                                   "r_rev": h["r_rev"], "v_tot": v}

    def _qp_transitions(self, S: dict, live: torch.Tensor) -> dict[str, torch.Tensor]:
        """``through_qp``: the QP's inputs of every live agent-step at ``s`` (``qp:*``) and ``s'``
        (``next_qp:*``), and the executed control in unit scale (``control``: the QP's solution
        for the sampled parameters, solved again as the rollout did)."""
        now, final = S["qp_inputs"].fields(), S["final_qp_inputs"].fields()
        out = {f"qp:{k}": v[live] for k, v in now.items()}
        out.update({f"next_qp:{k}": torch.cat([v[1:], final[k].unsqueeze(0)], 0)[live] for k, v in now.items()})
        inputs = self._mb_inputs(out, "qp:")
        with torch.no_grad():
            u, _ = self.safety_layer(inputs, self.spec.squash(S["raw"][live]).unsqueeze(1))
        out["control"] = through_qp.unit_control(self.safety_layer, inputs, u).squeeze(1)
        return out

    @staticmethod
    def _mb_inputs(mb: dict[str, torch.Tensor], prefix: str) -> SafetyInputs:
        """``[M, 1, ...]`` safety inputs of a minibatch's agent-steps (one QP each)."""
        return SafetyInputs.from_fields(mb, prefix).map(lambda t: t.unsqueeze(1))

    def _critic_action(self, mb: dict, raw: torch.Tensor, prefix: str) -> torch.Tensor:
        """The critics' action input for parameters ``raw [M, dim]``: ``sigmoid(raw)``, or with
        ``through_qp`` the QP's solution for them in unit scale (differentiable through the QP)."""
        if self.low_level_gradient != "through_qp":
            return torch.sigmoid(raw)
        inputs = self._mb_inputs(mb, prefix)
        u, _ = self.safety_layer(inputs, self.spec.squash(raw).unsqueeze(1))
        return through_qp.unit_control(self.safety_layer, inputs, u).squeeze(1).to(raw)

    # ------------------------------------------------------------------ update
    def _step(self, opt, loss, params):
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, self.cfg.offpolicy.max_grad_norm)
        opt.step()

    @torch.no_grad()
    def high_targets(self, mb: dict[str, torch.Tensor]) -> torch.Tensor:
        """``y [batch, R]``: ``R + γ^k Q̄_tot(s', z'*)``, no bootstrap for rows with no live agent at ``s'``."""
        nq = self.greedy_value(*(mb[f"next_{n}"] for n in ("obs", "state", "avail", "decide", "z", "elapsed", "alive")),
                               mb["members"], target=True)
        done = ~(mb["members"] & mb["next_alive"].unsqueeze(-2)).any(-1)
        return smdp_q_targets(mb["ret"], mb["k"], nq, done, self.cfg.ppo.gamma)

    def high_loss(self, mb: dict[str, torch.Tensor]) -> torch.Tensor:
        """QMIX's SMDP TD loss over the rows with a live agent."""
        q = self.q_tot(mb["obs"], mb["state"], mb["z"], mb["elapsed"], mb["decide"], mb["alive"], mb["members"])
        valid = (mb["members"] & mb["alive"].unsqueeze(-2)).any(-1).to(q.dtype)
        return ((q - self.high_targets(mb)).pow(2) * valid).sum() / valid.sum().clamp(min=1.0)

    def critic_loss(self, mb: dict[str, torch.Tensor], generator: torch.Generator) -> torch.Tensor:
        """SAC's twin-critic TD loss on a minibatch of agent-steps."""
        gamma, alpha = self.cfg.ppo.gamma, self.log_alpha.exp().detach()
        with torch.no_grad():
            nd = self.qp_actor.dist(mb["next_obs"])
            n_raw = gaussian_sample(nd, generator)
            nq1, nq2 = self.critic_target(mb["next_obs"], self._critic_action(mb, n_raw, "next_qp:"))
            y = soft_target(mb["reward"], mb["done"], nq1, nq2, unit_log_prob(nd, n_raw), alpha, gamma)
        taken = mb["control"] if self.low_level_gradient == "through_qp" else torch.sigmoid(mb["raw"])
        q1, q2 = self.critic(mb["obs"], taken)
        return 0.5 * ((q1 - y).pow(2).mean() + (q2 - y).pow(2).mean())

    def actor_losses(self, mb: dict[str, torch.Tensor], generator: torch.Generator):
        """SAC's actor loss (reparameterised through the critics), temperature loss, ``log π``."""
        dist = self.qp_actor.dist(mb["obs"])
        raw = gaussian_sample(dist, generator)
        logp = unit_log_prob(dist, raw)
        q1, q2 = self.critic(mb["obs"], self._critic_action(mb, raw, "qp:"))
        actor = actor_loss(q1, q2, logp, self.log_alpha.exp().detach())
        return actor, alpha_loss(self.log_alpha, logp, self.target_entropy), logp.detach()

    def update(self, batch: dict[str, dict[str, torch.Tensor]], generator: torch.Generator) -> dict[str, float]:
        """Store one iteration's transitions, then ``updates_high`` / ``updates_low`` gradient
        steps of each level whose buffer holds ``warmup`` transitions."""
        oc = self.cfg.offpolicy
        self.replay_high.add(batch["high"])
        self.replay_low.add(batch["low"])
        stats: dict[str, float] = {"charts/replay_high": len(self.replay_high),
                                   "charts/replay_low": len(self.replay_low)}
        if len(self.replay_high) >= oc.warmup:
            acc = 0.0
            params = [*self.q_net.parameters(), *self.mixer.parameters()]
            for _ in range(oc.updates_high):
                loss = self.high_loss(self.replay_high.sample(oc.batch_high, generator))
                self._step(self.opt_high, loss, params)
                polyak(self.q_net_target, self.q_net, oc.tau)
                polyak(self.mixer_target, self.mixer, oc.tau)
                acc += float(loss.detach())
            stats["losses/high_q_loss"] = acc / max(oc.updates_high, 1)
        if len(self.replay_low) >= oc.warmup:
            acc = {"critic_loss": 0.0, "actor_loss": 0.0, "entropy": 0.0}
            for _ in range(oc.updates_low):
                mb = self.replay_low.sample(oc.batch_low, generator)
                critic = self.critic_loss(mb, generator)
                self._step(self.opt_critic, critic, list(self.critic.parameters()))
                actor, a_loss, logp = self.actor_losses(mb, generator)
                self._step(self.opt_actor, actor, list(self.qp_actor.parameters()))  # (critic grads: zeroed next step)
                self._step(self.opt_alpha, a_loss, [self.log_alpha])
                polyak(self.critic_target, self.critic, oc.tau)
                for key, val in (("critic_loss", critic), ("actor_loss", actor), ("entropy", -logp.mean())):
                    acc[key] += float(val.detach())
            stats.update({f"losses/low_{k}": v / max(oc.updates_low, 1) for k, v in acc.items()})
            stats["losses/low_alpha"] = float(self.log_alpha.detach().exp())
        return stats

    # ------------------------------------------------------------------ checkpoints
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt_high": self.opt_high, "opt_actor": self.opt_actor, "opt_critic": self.opt_critic,
                "opt_alpha": self.opt_alpha}

    def extra_state(self) -> dict:
        return {"replay_high": self.replay_high.state_dict(), "replay_low": self.replay_low.state_dict(),
                "epsilon": self.epsilon}

    def load_extra_state(self, state: dict) -> None:
        self.replay_high.load_state_dict(state["replay_high"])
        self.replay_low.load_state_dict(state["replay_low"])
        self.epsilon = state["epsilon"]
