"""Float32 SAC in plain torch, laid out for a 2-core CPU (CleanRL style, one update function).

The algorithm is Stable-Baselines3's SAC as ``marta-train`` ran it before (the same losses,
order and defaults: twin critics with a clipped double-Q target, automatic entropy
coefficient with target entropy ``-dim(A)``, Polyak-averaged target critics, the actor and
``log alpha`` stepped with the critics' gradients of the same batch), written so that one
update does only the work it needs:

* both critics are one module (:class:`TwinCritic`): the first layer is one matrix product
  for both, the later layers batched products (``baddbmm``) over the two;
* the actor's loss backpropagates through the critics with their weights frozen, so no
  critic weight gradient is computed only to be thrown away (SB3 computes and zeroes it);
* one fused Adam step per optimiser (``fused=True``), the target update one
  ``_foreach_lerp_``;
* the replay buffer is preallocated float32 tensors; a transition is written once, straight
  from the binding's arrays (no per-step Python objects).

The actor is asymmetric: it sees the contract's 103 deployable values only, the critics the
whole observation ``[actor | privileged]`` (thesis 4.6.1.2). Its deterministic path
(:meth:`Actor.body`) is what ``marta-export`` puts in the ONNX file.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch as th
import torch.nn.functional as F
from torch import nn

# CAP the standard deviation of the actor (SB3's sac/policies.py values).
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0
CHECKPOINT_FORMAT = "marta-fastsac-1"


@dataclass
class SACConfig:
    """Hyper-parameters (thesis Table 3 defaults where it gives one)."""

    actor_size: int
    """values of the observation the actor sees (the contract's ``obs_size``)"""
    obs_size: int
    """values the critics see: actor plus privileged observation"""
    action_size: int
    actor_net: list[int] = field(default_factory=lambda: [512, 512])
    """hidden layers of the actor (thesis: 2 x 512 ReLU)"""
    critic_net: list[int] = field(default_factory=lambda: [512, 512])
    """hidden layers of each critic"""
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    """target smoothing coefficient"""
    batch: int = 256
    init_alpha: float = 1.0
    """initial entropy coefficient (SB3's ``ent_coef="auto"`` starts at 1)"""
    target_entropy: float | None = None
    """the entropy alpha steers the policy to, nats (``None``: SB3's ``-action_size``)"""
    actor_lr: float | None = None
    """the actor's learning rate (``None``: ``lr``)"""
    fixed_std: bool = False
    """the actor's log-std head is not trained: its exploration std stays where it was set
    (``set_exploration_std``). Adam steps every weight by about the rate whatever the
    gradient's size, so even a small alpha's entropy bonus widens a learned std fast"""
    actor_delay: int = 0
    """updates of the critics alone before the actor and alpha learn too (a fine-tune's
    critics first fit the new policy's data, then the actor follows them)"""


class Actor(nn.Module):
    """Squashed Gaussian policy ``a = tanh(u)``, ``u ~ N(mu(obs), exp(log_std(obs)))``."""

    def __init__(self, obs_size: int, action_size: int, hidden: list[int]):
        super().__init__()
        layers: list[nn.Module] = []
        last = obs_size
        for h in hidden:
            layers += [nn.Linear(last, h), nn.ReLU()]
            last = h
        self.trunk = nn.Sequential(*layers)
        self.mu = nn.Linear(last, action_size)
        self.log_std = nn.Linear(last, action_size)

    def body(self) -> nn.Module:
        """The mean path ``obs -> mu`` (before the tanh): what is exported."""
        return nn.Sequential(self.trunk, self.mu)

    def sample(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """A reparameterised action and its log-probability (the tanh's Jacobian included)."""
        z = self.trunk(obs)
        mu = self.mu(z)
        log_std = self.log_std(z).clamp(LOG_STD_MIN, LOG_STD_MAX)
        eps = th.randn_like(mu)
        u = mu + log_std.exp() * eps
        # log N(u; mu, std) summed over the action, minus log |d tanh(u) / du|; the latter in
        # the stable form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u)).
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return th.tanh(u), log_prob

    @th.no_grad()
    def act(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        if deterministic:
            return th.tanh(self.mu(self.trunk(obs)))
        return self.sample(obs)[0]


class TwinCritic(nn.Module):
    """``n`` Q-networks ``Q_k(obs, a)`` in one module.

    They share their input, so layer 1 of all of them is one ``[B, in] x [in, n*h]`` product
    (``weights[0]``, network ``k`` in columns ``k*h:(k+1)*h``); the later layers are stacked on
    a leading axis (``weights[i]``: ``[n, fan_in, fan_out]``) and run as one ``baddbmm`` over
    ``n``. Each network is initialised as ``nn.Linear`` would be
    (``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` for weights and biases).
    """

    def __init__(self, in_size: int, hidden: list[int], n: int = 2):
        super().__init__()
        self.n = n
        self.hidden0 = hidden[0]
        sizes = [in_size, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            bound = 1.0 / math.sqrt(fan_in)
            w_shape, b_shape = ((fan_in, n * fan_out), (n * fan_out,)) if i == 0 else ((n, fan_in, fan_out), (n, 1, fan_out))
            self.weights.append(nn.Parameter(th.empty(w_shape).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(th.empty(b_shape).uniform_(-bound, bound)))

    def forward(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """``[n, B]`` Q-values."""
        x = th.cat([obs, action], -1)
        # [B, in] @ [in, n*h] -> [B, n, h] -> [n, B, h]
        x = th.addmm(self.biases[0], x, self.weights[0]).view(-1, self.n, self.hidden0).transpose(0, 1)
        x = F.relu(x)
        last = len(self.weights) - 1
        for k in range(1, last + 1):
            x = th.baddbmm(self.biases[k], x, self.weights[k])
            if k < last:
                x = F.relu(x)
        return x.squeeze(-1)


class ReplayBuffer:
    """A ring of preallocated float32 transitions ``(obs, action, reward, next_obs, terminated)``.

    ``terminated`` is the environment's termination only: a time-limit truncation keeps
    bootstrapping from its final observation (as SB3's ``handle_timeout_termination``).
    """

    def __init__(self, capacity: int, obs_size: int, action_size: int, seed: int = 0):
        self.capacity = capacity
        self.obs = th.zeros(capacity, obs_size)
        self.next_obs = th.zeros(capacity, obs_size)
        self.action = th.zeros(capacity, action_size)
        self.reward = th.zeros(capacity)
        self.terminated = th.zeros(capacity)
        self.pos = 0
        self.size = 0
        self.gen = th.Generator().manual_seed(seed)

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        """Write ``n`` rows (numpy arrays or tensors; copied once, into the ring)."""
        n = len(reward)
        idx = (th.arange(n) + self.pos) % self.capacity if self.pos + n > self.capacity else slice(self.pos, self.pos + n)
        for dst, src in ((self.obs, obs), (self.action, action), (self.reward, reward),
                         (self.next_obs, next_obs), (self.terminated, terminated)):
            dst[idx] = th.as_tensor(src, dtype=th.float32)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch: int) -> tuple[th.Tensor, ...]:
        i = th.randint(0, self.size, (batch,), generator=self.gen)
        return self.obs[i], self.action[i], self.reward[i], self.next_obs[i], self.terminated[i]

    def state_dict(self) -> dict:
        n = self.size
        return {
            "obs": self.obs[:n].clone(), "next_obs": self.next_obs[:n].clone(), "action": self.action[:n].clone(),
            "reward": self.reward[:n].clone(), "terminated": self.terminated[:n].clone(),
            "pos": self.pos, "size": self.size, "capacity": self.capacity, "gen": self.gen.get_state(),
        }

    def load_state_dict(self, d: dict) -> None:
        n = int(d["size"])
        if n > self.capacity:
            raise ValueError(f"the saved buffer holds {n} transitions; this one has room for {self.capacity}")
        for k in ("obs", "next_obs", "action", "reward", "terminated"):
            getattr(self, k)[:n] = d[k]
        self.size = n
        self.pos = int(d["pos"]) % self.capacity if n == self.capacity else n
        self.gen.set_state(d["gen"])


class Laps:
    """Wall-clock time per named section, accumulated (``perf_counter``; CPU ops are synchronous)."""

    def __init__(self):
        self.s: dict[str, float] = {}
        self.t = time.perf_counter()

    def start(self) -> None:
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.s[name] = self.s.get(name, 0.0) + now - self.t
        self.t = now


class SAC:
    """Actor, twin critics, their targets, ``log alpha`` and the three optimisers."""

    def __init__(self, cfg: SACConfig, fused: bool = True):
        self.cfg = cfg
        self.actor = Actor(cfg.actor_size, cfg.action_size, cfg.actor_net)
        self.critic = TwinCritic(cfg.obs_size + cfg.action_size, cfg.critic_net)
        self.critic_target = TwinCritic(cfg.obs_size + cfg.action_size, cfg.critic_net)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = th.tensor([math.log(cfg.init_alpha)], requires_grad=True)
        self.target_entropy = -float(cfg.action_size) if cfg.target_entropy is None else float(cfg.target_entropy)
        opt = dict(lr=cfg.lr, fused=True) if fused else dict(lr=cfg.lr, foreach=True)
        if cfg.fixed_std:
            self.actor.log_std.requires_grad_(False)
        actor_params = [p for p in self.actor.parameters() if p.requires_grad]
        self.actor_opt = th.optim.Adam(actor_params, **{**opt, "lr": cfg.lr if cfg.actor_lr is None else cfg.actor_lr})
        self.critic_opt = th.optim.Adam(self.critic.parameters(), **opt)
        self.alpha_opt = th.optim.Adam([self.log_alpha], **opt)
        self.critic_params = list(self.critic.parameters())
        self.target_params = list(self.critic_target.parameters())
        self.updates = 0

    def update(self, batch: tuple[th.Tensor, ...], laps: Laps | None = None) -> dict[str, th.Tensor]:
        """One gradient step of alpha, the critics and the actor on ``batch``, then the targets.

        The order is SB3's: the actor's sample of ``obs`` serves the alpha loss and, after the
        critics' step, the actor loss. Returns the losses (tensors: reading them is the
        caller's choice, so that logging costs nothing when it is off)."""
        obs, action, reward, next_obs, terminated = batch
        cfg = self.cfg
        lap = laps.lap if laps is not None else (lambda _name: None)
        a_pi, logp_pi = self.actor.sample(obs[:, : cfg.actor_size])
        lap("actor_forward")
        # ALGO LOGIC: the entropy coefficient, stepped first; the losses below use its value
        # from before this step (SB3: ``ent_coef = exp(log_ent_coef.detach())``).
        train_actor = self.updates >= cfg.actor_delay
        alpha = self.log_alpha.detach().exp()
        alpha_loss = -(self.log_alpha * (logp_pi.detach() + self.target_entropy)).mean()
        if train_actor:
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
        lap("alpha")
        with th.no_grad():
            next_a, next_logp = self.actor.sample(next_obs[:, : cfg.actor_size])
            q_next = self.critic_target(next_obs, next_a).min(0).values - alpha * next_logp
            # Bootstrapped unless the episode terminated (a time limit still bootstraps).
            y = reward + (1.0 - terminated) * cfg.gamma * q_next
        lap("target")
        q = self.critic(obs, action)
        critic_loss = 0.5 * (q - y).pow(2).mean(1).sum()
        lap("critic_forward")
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        lap("critic_backward")
        self.critic_opt.step()
        lap("critic_optim")
        # The actor's loss through the critics just stepped, their weights frozen: only the
        # gradient with respect to the action flows back.
        for p in self.critic_params:
            p.requires_grad_(False)
        q_pi = self.critic(obs, a_pi).min(0).values
        for p in self.critic_params:
            p.requires_grad_(True)
        actor_loss = (alpha * logp_pi - q_pi).mean()
        lap("actor_loss_forward")
        if train_actor:
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            lap("actor_backward")
            self.actor_opt.step()
            lap("actor_optim")
        th._foreach_lerp_(self.target_params, self.critic_params, cfg.tau)
        lap("target_update")
        self.updates += 1
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "alpha_loss": alpha_loss.detach(), "alpha": alpha, "q_mean": q.detach().mean()}

    # -- checkpoints ------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "config": asdict(self.cfg),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "updates": self.updates,
        }

    def _load_networks(self, d: dict, alpha: float | None = None) -> None:
        """The actor, critics, targets and ``log alpha`` of checkpoint ``d`` (``alpha``, if
        given, in place of the checkpoint's entropy coefficient); not the optimisers."""
        self.actor.load_state_dict(d["actor"])
        self.critic.load_state_dict(d["critic"])
        self.critic_target.load_state_dict(d["critic_target"])
        with th.no_grad():
            self.log_alpha.copy_(d["log_alpha"] if alpha is None else th.tensor([math.log(alpha)]))

    @staticmethod
    def from_state_dict(d: dict, fused: bool = True) -> "SAC":
        check_format(d)
        sac = SAC(SACConfig(**d["config"]), fused=fused)
        sac._load_networks(d)
        sac.actor_opt.load_state_dict(d["actor_opt"])
        sac.critic_opt.load_state_dict(d["critic_opt"])
        sac.alpha_opt.load_state_dict(d["alpha_opt"])
        sac.updates = int(d["updates"])
        return sac


def set_exploration_std(actor: Actor, std: float) -> None:
    """Make ``actor``'s exploration std (before the tanh) ``std`` for every observation: its
    log-std head's weights zero, its bias ``log std``; the mean path is untouched. Training
    learns the head again from there. A residual kick is marginal on one leg: the squashed
    Gaussian of a young SAC (std near 1 before the tanh) topples it on every episode, so
    its critic sees no kick that stays up (``policies/experiments/video16-ft-fixed-std``)."""
    with th.no_grad():
        actor.log_std.weight.zero_()
        actor.log_std.bias.fill_(math.log(std))


def warm_start(d: dict, cfg: SACConfig, fused: bool = True, alpha: float | None = None) -> "SAC":
    """A new :class:`SAC` of ``cfg`` whose actor, critics, targets and ``log alpha`` are those
    of checkpoint ``d``, with fresh optimisers at ``cfg.lr`` (``marta-train --init-from``: a
    fine-tune keeps what was learned and changes how fast it learns on); ``alpha``, if given,
    replaces the checkpoint's entropy coefficient. Raises ``ValueError`` if the checkpoint's
    networks are not of ``cfg``'s shapes."""
    check_format(d)
    saved = SACConfig(**d["config"])
    shape = ("actor_size", "obs_size", "action_size", "actor_net", "critic_net")
    diff = [f"{k} {getattr(saved, k)} (here {getattr(cfg, k)})" for k in shape if getattr(saved, k) != getattr(cfg, k)]
    if diff:
        raise ValueError("checkpoint's networks differ: " + ", ".join(diff))
    sac = SAC(cfg, fused=fused)
    sac._load_networks(d, alpha)
    return sac


def check_format(d: object, path: Path | str = "checkpoint") -> None:
    """Raise ``ValueError`` unless ``d`` is a checkpoint of this module's format."""
    if not isinstance(d, dict) or d.get("format") != CHECKPOINT_FORMAT:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise ValueError(f"{path}: not a marta-train checkpoint (format {got!r}, expected {CHECKPOINT_FORMAT!r})")


def load_actor(path: Path) -> tuple[Actor, dict]:
    """The actor of a checkpoint written by ``marta-train`` (``model.pt`` or ``checkpoints/*.pt``)."""
    d = th.load(path, map_location="cpu", weights_only=False)
    check_format(d, path)
    cfg = SACConfig(**d["config"])
    actor = Actor(cfg.actor_size, cfg.action_size, cfg.actor_net)
    actor.load_state_dict(d["actor"])
    return actor.eval(), d
