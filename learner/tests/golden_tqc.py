"""Independent reference for the Rust TQC update (learner/tests/learner/golden.rs).

Reads DIR/input.json written by the Rust test (initial weights, minibatches, noise), runs the
gradient steps the way sb3-contrib's `TQC.train` does (same operation order, `torch.optim.Adam`,
`quantile_huber_loss`, `polyak_update`), with plain `nn.Linear` networks (one per critic), and
writes DIR/output.json with the losses of each step and the final parameters.

Usage: python learner/tests/golden_tqc.py DIR
"""

import json
import math
import sys

import torch as th
from torch import nn

th.set_default_dtype(th.float32)

LOG_STD_MIN, LOG_STD_MAX = -20, 2


def tensor(entry):
    return th.tensor(entry["data"], dtype=th.float32).reshape(entry["shape"])


def mlp(sizes, out, final_act=False):
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.latent_pi = mlp([obs_dim] + hidden, None)
        self.mu = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def load(self, d):
        with th.no_grad():
            for i in range(len(self.latent_pi) // 2):
                self.latent_pi[2 * i].weight.copy_(tensor(d[f"trunk.{i}.weight"]))
                self.latent_pi[2 * i].bias.copy_(tensor(d[f"trunk.{i}.bias"]))
            for head in ("mu", "log_std"):
                getattr(self, head).weight.copy_(tensor(d[f"{head}.weight"]))
                getattr(self, head).bias.copy_(tensor(d[f"{head}.bias"]))

    def dump(self):
        out = {}
        for i in range(len(self.latent_pi) // 2):
            out[f"trunk.{i}.weight"] = self.latent_pi[2 * i].weight
            out[f"trunk.{i}.bias"] = self.latent_pi[2 * i].bias
        for head in ("mu", "log_std"):
            out[f"{head}.weight"] = getattr(self, head).weight
            out[f"{head}.bias"] = getattr(self, head).bias
        return {k: v.detach().flatten().tolist() for k, v in out.items()}

    def action_log_prob(self, obs, eps):
        # sb3 Actor.get_action_dist_params + SquashedDiagGaussianDistribution
        latent = self.latent_pi(obs)
        mean = self.mu(latent)
        log_std = th.clamp(self.log_std(latent), LOG_STD_MIN, LOG_STD_MAX)
        dist = th.distributions.Normal(mean, th.ones_like(mean) * log_std.exp())
        gaussian_actions = dist.loc + eps * dist.scale  # rsample() with the given eps
        actions = th.tanh(gaussian_actions)
        log_prob = dist.log_prob(gaussian_actions).sum(dim=1)
        log_prob -= th.sum(th.log(1 - actions**2 + 1e-6), dim=1)
        return actions, log_prob


class Critics(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden, n_critics, n_quantiles):
        super().__init__()
        self.n_layers = len(hidden) + 1
        self.qfs = nn.ModuleList()
        for _ in range(n_critics):
            layers = mlp([obs_dim + act_dim] + hidden, None)
            layers.append(nn.Linear(hidden[-1], n_quantiles))
            self.qfs.append(layers)

    def load(self, d):
        # Rust stores layer l of all critics stacked: weight [C, out, in], bias [C, 1, out].
        with th.no_grad():
            for l in range(self.n_layers):
                w = tensor(d[f"layer.{l}.weight"])
                b = tensor(d[f"layer.{l}.bias"])
                for c, qf in enumerate(self.qfs):
                    qf[2 * l].weight.copy_(w[c])
                    qf[2 * l].bias.copy_(b[c, 0])

    def dump(self):
        out = {}
        for l in range(self.n_layers):
            w = th.stack([qf[2 * l].weight for qf in self.qfs])
            b = th.stack([qf[2 * l].bias.unsqueeze(0) for qf in self.qfs])
            out[f"layer.{l}.weight"] = w.detach().flatten().tolist()
            out[f"layer.{l}.bias"] = b.detach().flatten().tolist()
        return out

    def forward(self, obs, action):
        x = th.cat([obs, action], dim=1)
        return th.stack(tuple(qf(x) for qf in self.qfs), dim=1)


def quantile_huber_loss(current_quantiles, target_quantiles):
    # sb3_contrib.common.utils.quantile_huber_loss(..., sum_over_quantiles=False)
    n_quantiles = current_quantiles.shape[-1]
    cum_prob = (th.arange(n_quantiles, dtype=th.float) + 0.5) / n_quantiles
    cum_prob = cum_prob.view(1, 1, -1, 1)
    pairwise_delta = target_quantiles.unsqueeze(-2) - current_quantiles.unsqueeze(-1)
    abs_pairwise_delta = th.abs(pairwise_delta)
    huber_loss = th.where(abs_pairwise_delta > 1, abs_pairwise_delta - 0.5, pairwise_delta**2 * 0.5)
    loss = th.abs(cum_prob - (pairwise_delta.detach() < 0).float()) * huber_loss
    return loss.mean()


def polyak_update(params, target_params, tau):
    with th.no_grad():
        params, target_params = list(params), list(target_params)
        th._foreach_mul_(target_params, 1 - tau)
        th._foreach_add_(target_params, params, alpha=tau)


def main(d):
    inp = json.load(open(f"{d}/input.json"))
    cfg = inp["cfg"]
    O, A, H = inp["obs_dim"], inp["act_dim"], inp["hidden"]
    actor = Actor(O, A, H)
    actor.load(inp["actor"])
    critic = Critics(O, A, H, cfg["n_critics"], cfg["n_quantiles"])
    critic.load(inp["critic"])
    critic_target = Critics(O, A, H, cfg["n_critics"], cfg["n_quantiles"])
    critic_target.load(inp["critic_target"])
    for p in critic_target.parameters():
        p.requires_grad_(False)
    lr = cfg["learning_rate"]
    actor_opt = th.optim.Adam(actor.parameters(), lr=lr)
    critic_opt = th.optim.Adam(critic.parameters(), lr=lr)
    learn_ent = inp["log_ent_coef"] is not None
    if learn_ent:
        log_ent_coef = th.tensor([inp["log_ent_coef"]], dtype=th.float32).requires_grad_(True)
        ent_opt = th.optim.Adam([log_ent_coef], lr=lr)
    else:
        ent_coef_tensor = th.tensor(float(cfg["ent_coef_fixed"]))
    target_entropy = float(cfg["target_entropy"])
    n_target_quantiles = (cfg["n_quantiles"] - cfg["top_quantiles_to_drop_per_net"]) * cfg["n_critics"]
    gamma, tau = cfg["gamma"], cfg["tau"]

    steps = []
    for s in inp["steps"]:
        B = len(s["rewards"])
        obs = th.tensor(s["obs"]).reshape(B, O)
        actions = th.tensor(s["actions"]).reshape(B, A)
        rewards = th.tensor(s["rewards"]).reshape(B, 1)
        next_obs = th.tensor(s["next_obs"]).reshape(B, O)
        dones = th.tensor(s["dones"]).reshape(B, 1)
        eps_pi = th.tensor(s["eps_pi"]).reshape(B, A)
        eps_next = th.tensor(s["eps_next"]).reshape(B, A)

        # --- sb3_contrib.tqc.TQC.train, one gradient step ---
        actions_pi, log_prob = actor.action_log_prob(obs, eps_pi)
        log_prob = log_prob.reshape(-1, 1)
        ent_coef_loss = None
        if learn_ent:
            ent_coef = th.exp(log_ent_coef.detach())
            ent_coef_loss = -(log_ent_coef * (log_prob + target_entropy).detach()).mean()
        else:
            ent_coef = ent_coef_tensor
        ent_coef_value = ent_coef.item()
        if ent_coef_loss is not None:
            ent_opt.zero_grad()
            ent_coef_loss.backward()
            ent_opt.step()

        with th.no_grad():
            next_actions, next_log_prob = actor.action_log_prob(next_obs, eps_next)
            next_quantiles = critic_target(next_obs, next_actions)
            next_quantiles, _ = th.sort(next_quantiles.reshape(B, -1))
            next_quantiles = next_quantiles[:, :n_target_quantiles]
            target_quantiles = next_quantiles - ent_coef * next_log_prob.reshape(-1, 1)
            target_quantiles = rewards + (1 - dones) * gamma * target_quantiles
            target_quantiles.unsqueeze_(dim=1)

        current_quantiles = critic(obs, actions)
        critic_loss = quantile_huber_loss(current_quantiles, target_quantiles)
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()

        qf_pi = critic(obs, actions_pi).mean(dim=2).mean(dim=1, keepdim=True)
        actor_loss = (ent_coef * log_prob - qf_pi).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()

        polyak_update(critic.parameters(), critic_target.parameters(), tau)

        steps.append(
            {
                "critic_loss": critic_loss.item(),
                "actor_loss": actor_loss.item(),
                "ent_coef_loss": None if ent_coef_loss is None else ent_coef_loss.item(),
                "ent_coef": ent_coef_value,
            }
        )

    out = {
        "torch_version": th.__version__,
        "steps": steps,
        "actor": actor.dump(),
        "critic": critic.dump(),
        "critic_target": critic_target.dump(),
        "log_ent_coef": log_ent_coef.item() if learn_ent else None,
    }
    json.dump(out, open(f"{d}/output.json", "w"))


if __name__ == "__main__":
    main(sys.argv[1])
