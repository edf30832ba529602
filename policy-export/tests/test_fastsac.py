"""The fast SAC's parts against what they stand for (no simulator): the stacked critics are two
independent MLPs, the log-probability is the squashed Gaussian's, the actor's loss leaves the
critics' gradients alone, the replay buffer wraps and restores, a checkpoint resumes exactly."""

from __future__ import annotations

import math

import pytest
import torch as th
import torch.nn.functional as F

from marta_policy.fastsac import SAC, Actor, ReplayBuffer, SACConfig, TwinCritic, check_format, load_actor, set_exploration_std, warm_start


def mlp(x: th.Tensor, critic: TwinCritic, k: int) -> th.Tensor:
    """Network ``k`` of ``critic`` evaluated on its own, layer by layer."""
    n = len(critic.weights)
    h = critic.hidden0
    x = F.relu(x @ critic.weights[0][:, k * h : (k + 1) * h] + critic.biases[0][k * h : (k + 1) * h])
    for i in range(1, n):
        x = x @ critic.weights[i][k] + critic.biases[i][k, 0]
        if i < n - 1:
            x = F.relu(x)
    return x.squeeze(-1)


def test_twin_critic_is_two_independent_networks():
    th.manual_seed(0)
    c = TwinCritic(7 + 3, [16, 12])
    obs, act = th.randn(5, 7), th.randn(5, 3)
    q = c(obs, act)
    assert q.shape == (2, 5)
    x = th.cat([obs, act], -1)
    for k in range(2):
        assert th.allclose(q[k], mlp(x, c, k), atol=1e-6)
    # Different initial weights (an ensemble of one network twice would be no double-Q).
    assert not th.allclose(q[0], q[1])
    # nn.Linear's initialisation bound, 1 / sqrt(fan_in).
    assert c.weights[0].abs().max() <= 1 / math.sqrt(10) and c.weights[1].abs().max() <= 1 / math.sqrt(16)


def test_log_prob_is_the_squashed_gaussians():
    th.manual_seed(1)
    actor = Actor(6, 4, [32])
    obs = th.randn(64, 6)
    th.manual_seed(2)
    a, logp = actor.sample(obs)
    # The same draw through torch.distributions: N(mu, std), then tanh's Jacobian.
    th.manual_seed(2)
    z = actor.trunk(obs)
    mu, log_std = actor.mu(z), actor.log_std(z).clamp(-20, 2)
    eps = th.randn_like(mu)
    u = mu + log_std.exp() * eps
    # In float64: the naive log(1 - tanh(u)^2) loses digits in float32 where |u| is large.
    mu64, std64, u64 = mu.double(), log_std.exp().double(), u.double()
    want = th.distributions.Normal(mu64, std64).log_prob(u64).sum(-1) - th.log(1 - th.tanh(u64) ** 2).sum(-1)
    assert th.allclose(a, th.tanh(u), atol=1e-6)
    assert th.allclose(logp.double(), want, atol=1e-4), (logp - want).abs().max()
    # The deterministic action is tanh of the mean, which is what is exported.
    assert th.allclose(actor.act(obs, deterministic=True), th.tanh(actor.body()(obs)), atol=1e-7)


def small_sac(seed: int = 0) -> tuple[SAC, ReplayBuffer]:
    th.manual_seed(seed)
    cfg = SACConfig(actor_size=5, obs_size=8, action_size=3, actor_net=[16, 16], critic_net=[16, 16], batch=32)
    sac = SAC(cfg)
    buf = ReplayBuffer(200, 8, 3, seed=seed)
    g = th.Generator().manual_seed(seed)
    buf.add(th.randn(100, 8, generator=g), th.rand(100, 3, generator=g) * 2 - 1, th.randn(100, generator=g),
            th.randn(100, 8, generator=g), (th.rand(100, generator=g) < 0.1).float())
    return sac, buf


def test_actor_loss_does_not_touch_the_critics():
    sac, buf = small_sac()
    critic_before = [p.detach().clone() for p in sac.critic.parameters()]
    grads = {}
    orig_step = sac.critic_opt.step

    def spy():
        grads["critic"] = [p.grad.clone() for p in sac.critic.parameters()]
        orig_step()

    sac.critic_opt.step = spy
    sac.update(buf.sample(32))
    # The critics moved by their own step only: the gradients at their step are the TD
    # loss's, and after the actor's backward they are those still (no actor-loss gradient).
    assert all(p.requires_grad for p in sac.critic.parameters())
    for p, g in zip(sac.critic.parameters(), grads["critic"]):
        assert th.equal(p.grad, g)
    assert any(not th.equal(a, b) for a, b in zip(critic_before, sac.critic.parameters()))
    # The targets moved towards the critics by tau.
    assert sac.updates == 1


def test_target_update_is_polyak():
    sac, buf = small_sac()
    before = [p.detach().clone() for p in sac.critic_target.parameters()]
    sac.update(buf.sample(32))
    tau = sac.cfg.tau
    for t0, t1, c in zip(before, sac.critic_target.parameters(), sac.critic.parameters()):
        assert th.allclose(t1, (1 - tau) * t0 + tau * c, atol=1e-7)


def test_replay_buffer_wraps_and_restores():
    buf = ReplayBuffer(5, 2, 1)
    for k in range(3):
        rows = th.arange(3 * k, 3 * k + 3, dtype=th.float32)
        buf.add(rows[:, None].repeat(1, 2), rows[:, None], rows, rows[:, None].repeat(1, 2) + 100, th.zeros(3))
    # 9 rows through a ring of 5: rows 5..8 and 4 remain, the next write goes to slot 4.
    assert buf.size == 5 and buf.pos == 4
    assert sorted(buf.reward.tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]
    copy = ReplayBuffer(5, 2, 1)
    copy.load_state_dict(buf.state_dict())
    assert copy.pos == 4 and th.equal(copy.next_obs, buf.next_obs)
    assert all(th.equal(x, y) for x, y in zip(copy.sample(16), buf.sample(16)))
    with pytest.raises(ValueError, match="room for 2"):
        ReplayBuffer(2, 2, 1).load_state_dict(buf.state_dict())


def test_checkpoint_resumes_exactly(tmp_path):
    sac, buf = small_sac()
    for _ in range(3):
        sac.update(buf.sample(32))
    state = sac.state_dict()
    path = tmp_path / "model.pt"
    th.save(state, path)
    resumed = SAC.from_state_dict(th.load(path, weights_only=False))
    batch = buf.sample(32)
    th.manual_seed(5)
    a = sac.update(batch)
    th.manual_seed(5)
    b = resumed.update(batch)
    for k in a:
        assert th.equal(a[k], b[k]), k
    for p, q in zip(sac.actor.parameters(), resumed.actor.parameters()):
        assert th.equal(p, q)
    actor, d = load_actor(path)
    assert d["updates"] == 3 and isinstance(actor, Actor)


def test_a_warm_start_keeps_the_networks_and_alpha_and_takes_the_new_rate():
    sac, buf = small_sac()
    for _ in range(3):
        sac.update(buf.sample(32))
    cfg = SACConfig(**{**sac.state_dict()["config"], "lr": 1e-5})
    warm = warm_start(sac.state_dict(), cfg)
    obs = buf.sample(8)[0][:, : cfg.actor_size]
    assert th.equal(sac.actor.act(obs, True), warm.actor.act(obs, True))
    for p, q in zip(sac.critic_target.parameters(), warm.critic_target.parameters()):
        assert th.equal(p, q)
    assert th.equal(sac.log_alpha, warm.log_alpha) and warm.updates == 0
    assert all(g["lr"] == 1e-5 for opt in (warm.actor_opt, warm.critic_opt, warm.alpha_opt) for g in opt.param_groups)
    # one step at the new rate moves the actor less than one at the old rate
    batch = buf.sample(32)
    before = [p.detach().clone() for p in warm.actor.parameters()]
    th.manual_seed(1)
    warm.update(batch)
    th.manual_seed(1)
    sac.update(batch)
    moved = max((p - b).abs().max().item() for p, b in zip(warm.actor.parameters(), before))
    assert 0 < moved < 1e-4
    assert warm_start(sac.state_dict(), cfg, alpha=0.01).log_alpha.item() == pytest.approx(math.log(0.01))
    other = SACConfig(**{**cfg.__dict__, "actor_net": [16]})
    with pytest.raises(ValueError, match=r"actor_net \[.*\] \(here \[16\]\)"):
        warm_start(sac.state_dict(), other)


def test_the_target_entropy_steers_alpha():
    sac, buf = small_sac()
    assert sac.target_entropy == -3.0, "SB3's default: minus the action size"
    low = SAC(SACConfig(**{**sac.cfg.__dict__, "target_entropy": -30.0}))
    assert low.target_entropy == -30.0
    # The policy's entropy is far above -30 nats: alpha falls; at a target above it, it rises.
    high = SAC(SACConfig(**{**sac.cfg.__dict__, "target_entropy": 30.0}))
    for s in (low, high):
        s.update(buf.sample(32))
    assert low.log_alpha.item() < 0 < high.log_alpha.item()


def test_the_exploration_std_is_set_and_the_mean_kept():
    sac, buf = small_sac()
    obs = buf.sample(16)[0][:, : sac.cfg.actor_size]
    mean = sac.actor.act(obs, True)
    set_exploration_std(sac.actor, 0.1)
    assert th.equal(mean, sac.actor.act(obs, True))
    z = sac.actor.trunk(obs)
    assert th.allclose(sac.actor.log_std(z).exp(), th.full((16, sac.cfg.action_size), 0.1))
    th.manual_seed(0)
    spread = (sac.actor.act(obs) - mean).abs().max().item()
    assert 0 < spread < 0.6, "tanh(mu + 0.1 eps) stays within a few tenths of tanh(mu)"


def test_the_actor_waits_for_the_critics_for_its_delay():
    sac, buf = small_sac()
    sac = SAC(SACConfig(**{**sac.cfg.__dict__, "actor_delay": 2}))
    actor0 = [p.detach().clone() for p in sac.actor.parameters()]
    critic0 = [p.detach().clone() for p in sac.critic.parameters()]
    alpha0 = sac.log_alpha.item()
    for _ in range(2):
        sac.update(buf.sample(32))
    assert all(th.equal(p, q) for p, q in zip(sac.actor.parameters(), actor0))
    assert sac.log_alpha.item() == alpha0
    assert not all(th.equal(p, q) for p, q in zip(sac.critic.parameters(), critic0))
    sac.update(buf.sample(32))
    assert not all(th.equal(p, q) for p, q in zip(sac.actor.parameters(), actor0)) and sac.log_alpha.item() != alpha0


def test_a_fixed_std_stays_and_the_actor_takes_its_own_rate():
    sac, buf = small_sac()
    sac = SAC(SACConfig(**{**sac.cfg.__dict__, "fixed_std": True, "actor_lr": 1e-6}))
    set_exploration_std(sac.actor, 0.1)
    head = [p.detach().clone() for p in sac.actor.log_std.parameters()]
    mu = sac.actor.mu.weight.detach().clone()
    for _ in range(3):
        sac.update(buf.sample(32))
    assert all(th.equal(p, q) for p, q in zip(sac.actor.log_std.parameters(), head))
    moved = (sac.actor.mu.weight - mu).abs().max().item()
    assert 0 < moved <= 3.01e-6, "three Adam steps of at most the actor's rate"
    assert sac.critic_opt.param_groups[0]["lr"] == sac.cfg.lr and sac.actor_opt.param_groups[0]["lr"] == 1e-6


def test_a_foreign_file_is_refused(tmp_path):
    path = tmp_path / "x.pt"
    th.save({"weights": th.zeros(3)}, path)
    with pytest.raises(ValueError, match=r"x.pt: not a marta-train checkpoint"):
        load_actor(path)
    with pytest.raises(ValueError, match="not a marta-train checkpoint"):
        check_format([1, 2])
