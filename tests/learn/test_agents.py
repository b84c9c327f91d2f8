import numpy as np
import pytest
import torch

from hotstick.core.robot import DQ_MAX_RAD_S
from hotstick.learn.agents import DDPGAgent, Polyak, soft_update
from hotstick.learn.networks import Actor, ObservationNormalizer
from hotstick.learn.replay import PrioritizedReplay
from tests.learn.plain_agents import plain_ddpg, plain_dqn


def _buffer(n=500, obs=78, seed=0):
    rng = np.random.default_rng(seed)
    buf = PrioritizedReplay(n, obs, 6)
    for _ in range(n):
        o = rng.normal(size=obs)
        a = rng.uniform(-1, 1, 6)
        buf.add(o, a, float(-np.abs(a).sum()), o + 0.01, float(rng.random() < 0.1))
    return buf, rng


def test_ddpg_critic_learns_a_fixed_reward_and_priorities_follow():
    torch.manual_seed(0)
    # Low-dimensional observations: the critic must explain the reward by the action, not memorize states.
    agent = plain_ddpg(4, (64, 64), 1e-3, 1e-3, 0.9, 0.01, 0.1)
    buf, rng = _buffer(obs=4)
    obs = torch.as_tensor(buf.storage.data["obs"][:200])
    with torch.no_grad():
        before = agent.actor.normalized(obs).abs().mean()
    losses = []
    for _ in range(600):
        b = buf.sample(64, rng)
        stats, td = agent.update(b)
        buf.update_priorities(b.indices, td)
        losses.append(stats["critic_loss"])
        assert td.shape == (64,) and np.all(np.isfinite(td))
    assert np.mean(losses[-30:]) < 0.5 * np.mean(losses[:30])
    # The actor sits at the reward's optimum (small actions) where the critic says so.
    with torch.no_grad():
        a = agent.actor.normalized(obs)
        assert agent.critic(obs, a).mean() > agent.critic(obs, torch.full_like(a, 0.8)).mean()
        assert a.abs().mean() < 0.3 or a.abs().mean() < before


def test_actor_output_is_rad_per_second_within_limits():
    actor = Actor(10, (16,))
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(100.0)  # saturate
        out = actor(torch.randn(100, 10) * 100)
    limit = torch.as_tensor(DQ_MAX_RAD_S, dtype=torch.float32)
    assert torch.all(out.abs() <= limit + 1e-6)
    assert torch.allclose(out.abs().max(0).values, limit, atol=1e-3)


def test_a_speed_limited_policy_never_commands_past_its_fraction():
    agent = plain_ddpg(
        10, (16,), 1e-3, 1e-3, 0.9, 0.01, exploration_noise=5.0, target_noise=5.0, max_speed_fraction=0.5
    )
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.mul_(100.0)  # saturate
        out = agent.actor(torch.randn(100, 10) * 100)
    limit = 0.5 * torch.as_tensor(DQ_MAX_RAD_S, dtype=torch.float32)
    assert torch.all(out.abs() <= limit + 1e-6)  # the exported rad/s
    assert torch.allclose(out.abs().max(0).values, limit, atol=1e-3)
    rng = np.random.default_rng(0)
    acts = np.array([agent.act(rng.normal(size=10) * 100, rng, explore=True) for _ in range(200)])
    assert np.abs(acts).max() <= 0.5 and np.abs(acts).max() == 0.5  # exploration clipped to it, and reaching it


def test_the_approach_slowdown_holds_commands_and_exploration_to_its_ramp():
    from hotstick.core.observation import LAYOUT, SLICES

    agent = plain_ddpg(
        LAYOUT.size,
        (16,),
        1e-3,
        1e-3,
        0.9,
        0.01,
        exploration_noise=5.0,
        max_speed_fraction=0.5,
        approach_slowdown_m=0.2,
    )
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.mul_(100.0)  # saturate
    rng = np.random.default_rng(0)
    limit = torch.as_tensor(DQ_MAX_RAD_S, dtype=torch.float32)
    # Distance to the target -> the expected cap: the floor (0.2) at the target, linear to 0.5 at 0.2 m.
    for d, cap in ((0.0, 0.1), (0.1, 0.3), (0.2, 0.5), (0.8, 0.5)):
        obs = rng.normal(size=(100, LAYOUT.size)).astype(np.float32) * 100
        direction = rng.normal(size=(100, 3))
        obs[:, SLICES["tip_to_target_m"]] = d * direction / np.linalg.norm(direction, axis=1, keepdims=True)
        with torch.no_grad():
            out = agent.actor(torch.as_tensor(obs))
        assert torch.allclose(out.abs().max(0).values, cap * limit, rtol=1e-3), d  # saturated, at the cap
        acts = np.array([agent.act(o, rng, explore=True) for o in obs])
        assert np.abs(acts).max() <= cap + 1e-6 and np.isclose(np.abs(acts).max(), cap), d


def test_the_clearance_slowdown_holds_the_cap_to_the_nearest_hazards_ramp():
    from hotstick.core.observation import LAYOUT, SLICES

    actor = Actor(LAYOUT.size, (16,), speed_fraction=0.5, clearance_slowdown_m=0.2, clearance_floor=0.3)
    od, cm = SLICES["obstacle_distance_m"], SLICES["conductor_margin_m"]
    far = np.zeros(LAYOUT.size, np.float32)
    far[od], far[cm] = 1.5, 1.5
    far[SLICES["tip_to_target_m"]] = [1.0, 0.0, 0.0]

    def cap(**set_to):
        o = far.copy()
        for field, (i, v) in set_to.items():
            o[SLICES[field].start + i] = v
        with torch.no_grad():
            return float(actor.cap(torch.as_tensor(o)[None])[0, 0])

    assert cap() == pytest.approx(0.5)  # nothing near: the speed fraction
    # The ramp: the floor at contact, linear to the full cap at 0.2 m, for any capsule from the elbow on.
    for i, d, expected in ((2, 0.0, 0.15), (4, 0.1, 0.325), (7, 0.2, 0.5), (5, -0.05, 0.15)):
        assert cap(obstacle_distance_m=(i, d)) == pytest.approx(expected), (i, d)
    assert cap(conductor_margin_m=(6, 0.05)) == pytest.approx(0.5 * (0.3 + 0.7 * 0.25))  # the MAD too
    # The shoulder and upper arm sit by the ground by construction: they do not slow the arm.
    assert cap(obstacle_distance_m=(0, 0.04)) == cap(obstacle_distance_m=(1, 0.06)) == pytest.approx(0.5)
    # With the approach slowdown both apply.
    both = Actor(LAYOUT.size, (16,), speed_fraction=0.5, approach_slowdown_m=0.2, clearance_slowdown_m=0.2)
    o = far.copy()
    o[SLICES["tip_to_target_m"]] = [0.1, 0.0, 0.0]
    o[od.start + 3] = 0.1
    with torch.no_grad():
        assert float(both.cap(torch.as_tensor(o)[None])[0, 0]) == pytest.approx(0.5 * 0.6 * 0.65)


def test_normalizer_matches_batch_statistics():
    norm = ObservationNormalizer(3)
    rng = np.random.default_rng(1)
    data = rng.normal(loc=[1, -2, 5], scale=[0.5, 2, 3], size=(3000, 3))
    for chunk in np.array_split(data, 17):
        norm.update(torch.as_tensor(chunk, dtype=torch.float32))
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), atol=1e-3)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-3)


def test_soft_update_moves_by_tau_and_copies_buffers():
    a, b = Actor(4, (8,)), Actor(4, (8,))
    b.norm.mean.fill_(3.0)
    before = [p.clone() for p in a.parameters()]
    soft_update(a, b, 0.25)
    for p0, pa, pb in zip(before, a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, 0.75 * p0 + 0.25 * pb)
    assert torch.all(a.norm.mean == 3.0)


def test_one_polyak_over_several_pairs_is_a_soft_update_of_each():
    targets, sources = [Actor(4, (8,)) for _ in range(2)], [Actor(4, (8,)) for _ in range(2)]
    reference = [Actor(4, (8,)) for _ in range(2)]
    for r, t in zip(reference, targets):
        r.load_state_dict(t.state_dict())
    polyak = Polyak(list(zip(targets, sources)), 0.1)
    for _ in range(3):
        polyak()
        for r, s in zip(reference, sources):
            soft_update(r, s, 0.1)
    for r, t in zip(reference, targets):
        for pr, pt in zip(r.state_dict().values(), t.state_dict().values()):
            assert torch.equal(pr, pt)


def test_the_update_shares_normalized_batches_without_changing_the_td_target():
    # The update normalizes each batch once for the networks that share statistics (both critics and
    # the actor; both target critics). Its TD errors must be exactly those of the modules' own forward.
    torch.manual_seed(3)
    agent = plain_ddpg(6, (32, 32), 1e-3, 1e-3, 0.9, 0.01, 0.1, twin_critics=True, policy_delay=1)
    assert agent.critic.norm is agent.actor.norm is agent.critic2.norm
    assert agent.critic2_target.norm is agent.critic_target.norm
    buf, rng = _buffer(obs=6)
    agent.observe(buf.storage.data["obs"][:200])
    for _ in range(5):  # the targets' statistics now lag and differ from the online ones
        agent.update(buf.sample(32, rng))
        agent.observe(buf.storage.data["obs"][200:260] * 2.0)
    b = buf.sample(32, rng)
    fields = ("obs", "action", "reward", "next_obs", "done")
    t = {k: torch.as_tensor(getattr(b, k), dtype=torch.float32) for k in fields}
    with torch.no_grad():
        a_next = agent.actor_target.normalized(t["next_obs"])
        q_next = torch.minimum(agent.critic_target(t["next_obs"], a_next), agent.critic2_target(t["next_obs"], a_next))
        discount = agent.gamma ** torch.as_tensor(b.steps, dtype=torch.float32)
        y = t["reward"] + discount * (1.0 - t["done"]) * q_next
        expected = (y - agent.critic(t["obs"], t["action"])).numpy()
    _, td = agent.update(b)
    np.testing.assert_array_equal(td, expected)


def test_dqn_acts_from_its_table_and_learns():
    torch.manual_seed(0)
    agent = plain_dqn(4, (64,), 1e-3, 0.9, 0.01, 0.05)
    buf, rng = _buffer(obs=4)
    # Replace the stored actions with rows of the discrete table.
    k = rng.integers(agent.n_actions, size=len(buf))
    buf.storage.data["action"][:] = agent.q.actions[k].numpy()
    buf.storage.data["reward"][:] = (k == 3).astype(np.float32)  # only action 3 pays
    for _ in range(400):
        b = buf.sample(64, rng)
        _, td = agent.update(b)
        buf.update_priorities(b.indices, td)
    a = agent.act(buf.storage.data["obs"][0], rng, explore=False)
    np.testing.assert_array_equal(a, agent.q.actions[3].numpy())
    rad_s = agent.q(torch.as_tensor(buf.storage.data["obs"][:1]))
    np.testing.assert_allclose(rad_s.numpy()[0], agent.q.actions[3].numpy() * DQ_MAX_RAD_S, rtol=1e-6)


def _critic_preferring_large_first_joint(agent: DDPGAgent, obs_size: int) -> None:
    """Q(s, a) = relu(a_0): the critic rates a larger first-joint action higher, whatever the state."""
    with torch.no_grad():
        for m in agent.critic.net:
            if isinstance(m, torch.nn.Linear):
                m.weight.zero_()
                m.bias.zero_()
                m.weight[0, 0] = 1.0
        agent.critic.net[0].weight[0, 0] = 0.0
        agent.critic.net[0].weight[0, obs_size] = 1.0


def test_behaviour_cloning_follows_only_demonstrations_the_critic_rates_higher():
    from hotstick.learn.replay import UniformReplay

    for demo_a0, kept in ((1.0, True), (-0.9, False)):  # tanh never reaches 1: that demo stays better
        torch.manual_seed(0)
        # critic_lr 0: the critic stays as built; only the actor's behaviour-cloning term is under test.
        agent = plain_ddpg(4, (32, 32), 1e-2, 0.0, 0.9, 0.01, 0.1, demo_bc_weight=50.0)
        _critic_preferring_large_first_joint(agent, 4)
        buf, rng = _buffer(n=200, obs=4)
        demos = UniformReplay(200, 4, 6)
        for _ in range(200):
            o = rng.normal(size=4)
            demos.add(o, np.r_[demo_a0, np.full(5, 0.5)], 0.0, o, 0.0)
        stats = {}
        for _ in range(150):
            stats, _ = agent.update(buf.sample(64, rng), demos.sample(64, rng))
        a = agent.actor.normalized(torch.as_tensor(demos.storage.data["obs"][:50])).detach()
        # The other joints follow the demonstration only where the filter kept it.
        assert (stats["bc_kept"] > 0.5) == kept
        assert (bool((a[:, 1:] - 0.5).abs().mean() < 0.2)) == kept


def _indifferent_critic(agent: DDPGAgent) -> None:
    """A critic that rates every action alike (its output layer zeroed; critic_lr 0 keeps it so)."""
    with torch.no_grad():
        for critic in (agent.critic, agent.critic2):
            if critic is not None:
                critic.net[-1].weight.zero_()


def _replay_with_next(obs_of_next, n=256, seed=0):
    from hotstick.learn.replay import UniformReplay

    rng = np.random.default_rng(seed)
    buf = UniformReplay(n, 4, 6)
    for _ in range(n):
        o = rng.normal(size=4)
        buf.add(o, rng.uniform(-1, 1, 6), 0.0, obs_of_next(o), 0.0)
    return buf, rng


def test_the_action_penalty_shrinks_commands_the_critic_is_indifferent_to():
    obs = torch.randn(200, 4, generator=torch.Generator().manual_seed(1))
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        agent = plain_ddpg(4, (32, 32), 1e-2, 0.0, 0.9, 0.01, 0.1, twin_critics=True, action_l2=weight)
        _indifferent_critic(agent)
        with torch.no_grad():
            agent.actor.net[-2].bias.fill_(1.5)  # a saturating actor, as the paper policy's wrists
            before = agent.actor.normalized(obs).abs().mean().item()
        buf, rng = _replay_with_next(lambda o: o)
        stats = {}
        for _ in range(200):
            stats, _ = agent.update(buf.sample(64, rng))
        with torch.no_grad():
            after = agent.actor.normalized(obs).abs().mean().item()
        if weight == 0.0:
            assert "action_l2" not in stats and after == before  # nothing else moves the actor here
        else:
            assert before > 0.8 and after < 0.1 and stats["action_l2"] < 0.05


def test_the_smoothness_term_brings_the_commands_of_successive_states_together():
    obs = torch.randn(200, 4, generator=torch.Generator().manual_seed(1))

    def gap(agent):
        with torch.no_grad():
            return (agent.actor.normalized(obs) - agent.actor.normalized(-obs)).pow(2).mean().item()

    torch.manual_seed(0)
    agent = plain_ddpg(4, (32, 32), 3e-3, 0.0, 0.9, 0.01, 0.1, action_smoothness=1.0)
    _indifferent_critic(agent)
    with torch.no_grad():
        agent.actor.net[0].weight.mul_(5.0)  # commands that change sharply from state to state
    before = gap(agent)
    buf, rng = _replay_with_next(lambda o: -o)  # each transition's next state: the mirrored one
    for _ in range(300):
        stats, _ = agent.update(buf.sample(64, rng))
    assert before > 0.01 and gap(agent) < 0.1 * before
    assert stats["action_smoothness"] < 0.1 * before


def test_critic_layer_norm_normalizes_the_critics_hidden_layers_and_leaves_the_actor_alone():
    torch.manual_seed(0)
    plain = plain_ddpg(4, (32, 32), 1e-3, 1e-3, 0.9, 0.01, 0.1, twin_critics=True)
    torch.manual_seed(0)
    agent = plain_ddpg(4, (32, 32), 1e-3, 1e-3, 0.9, 0.01, 0.1, twin_critics=True, critic_layer_norm=True)
    for critic in (agent.critic, agent.critic2, agent.critic_target, agent.critic2_target):
        assert sum(isinstance(m, torch.nn.LayerNorm) for m in critic.net) == 2
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in agent.actor.modules())
    assert agent.actor.state_dict().keys() == plain.actor.state_dict().keys()  # the export is unchanged
    # Whatever the scale of the input, each hidden layer reaches its ReLU at zero mean and unit spread.
    seen = []
    agent.critic.net[1].register_forward_hook(lambda _m, _i, out: seen.append(out.detach()))
    agent.critic(torch.randn(64, 4) * 100.0, torch.randn(64, 6))
    assert torch.allclose(seen[0].mean(-1), torch.zeros(64), atol=1e-4)
    assert torch.allclose(seen[0].std(-1, unbiased=False), torch.ones(64), atol=1e-2)
    buf, rng = _replay_with_next(lambda o: o)
    for _ in range(20):
        stats, td = agent.update(buf.sample(32, rng))
    assert np.isfinite(td).all() and np.isfinite(stats["critic_loss"])


def test_the_deployed_actor_is_the_target_when_asked_and_exploration_stays_online():
    torch.manual_seed(0)
    agent = plain_ddpg(4, (32, 32), 1e-3, 1e-3, 0.9, 0.01, exploration_noise=0.0, deployed_actor="target")
    buf, rng = _buffer(obs=4)
    for _ in range(50):
        agent.update(buf.sample(32, rng))
    obs = np.asarray(buf.storage.data["obs"][0])
    with torch.no_grad():
        online = agent.actor.normalized(torch.as_tensor(obs)[None])[0].numpy()
        target = agent.actor_target.normalized(torch.as_tensor(obs)[None])[0].numpy()
    assert np.abs(online - target).max() > 1e-4  # 50 updates at tau 0.01 leave the average behind
    assert agent.policy is agent.actor_target  # what an export takes
    np.testing.assert_allclose(agent.act(obs, rng, explore=False), target, atol=1e-6)
    np.testing.assert_allclose(agent.act(obs, rng, explore=True), online, atol=1e-6)  # noise 0: the online actor
    agent.deployed_actor = "online"
    assert agent.policy is agent.actor
    np.testing.assert_allclose(agent.act(obs, rng, explore=False), online, atol=1e-6)
    with pytest.raises(ValueError, match="deployed_actor"):
        plain_ddpg(4, (32,), 1e-3, 1e-3, 0.9, 0.01, 0.1, deployed_actor="average")
