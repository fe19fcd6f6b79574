"""Flow conventions, noise-level samplers (against diffusers' scheduler grid and GR00T's Beta mapping),
the Euler sampler and the loss terms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.models import flow, losses


def test_shifted_sigma_is_the_diffusers_training_grid():
    diffusers = pytest.importorskip("diffusers")
    sched = diffusers.FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=5.0)
    idx = np.array([0, 1, 17, 250, 500, 998, 999])
    u = (idx + 0.5) / 1000.0
    ours = np.asarray(flow.shifted_sigma(jnp.asarray(u, jnp.float32), 5.0, 1000))
    np.testing.assert_allclose(ours, sched.sigmas.numpy()[idx], atol=5e-7)  # fp32 linspace rounding


def test_video_sigma_distribution_and_explicit_rng():
    key = jax.random.PRNGKey(0)
    s = np.asarray(flow.sample_video_sigma(key, 200_000))
    assert s.min() >= 0.00498 and s.max() <= 1.0
    assert abs(s.mean() - 0.79) < 0.01  # logit-normal + shift 5 (reference section 2)
    np.testing.assert_array_equal(s[:10], np.asarray(flow.sample_video_sigma(key, 200_000))[:10])
    assert not np.array_equal(s[:10], np.asarray(flow.sample_video_sigma(jax.random.PRNGKey(1), 200_000))[:10])


def test_action_tau_is_beta_on_the_high_noise_side():
    tau = np.asarray(flow.sample_action_tau(jax.random.PRNGKey(0), 200_000))
    assert tau.min() >= 1 - 0.999 - 1e-7 and tau.max() <= 1.0
    # GR00T: t = 0.999 (1 - u), u ~ Beta(1.5, 1): mean t ~ 0.40, P(t < 0.1) ~ 0.147; tau = 1 - t.
    assert abs(tau.mean() - (1 - 0.999 * 0.4)) < 3e-3
    assert abs((tau > 0.9).mean() - (1 - (1 - 0.1 / 0.999) ** 1.5)) < 4e-3
    np.testing.assert_allclose(np.asarray(flow.beta_to_tau(jnp.array([0.0, 1.0]))), [0.001, 1.0], atol=1e-7)


def test_buckets_and_interpolation():
    b = flow.tau_bucket(jnp.array([0.0, 0.0004, 0.2505, 0.75, 0.9999, 1.0]))
    assert b.dtype == jnp.int32 and b.tolist() == [0, 0, 250, 750, 999, 999]
    g = np.random.default_rng(0)
    x, eps = g.standard_normal((2, 3, 4)), g.standard_normal((2, 3, 4))
    np.testing.assert_allclose(flow.interpolate(x, eps, jnp.zeros(2)), x, rtol=1e-6)
    np.testing.assert_allclose(flow.interpolate(x, eps, jnp.ones(2)), eps, rtol=1e-6)
    mid = flow.interpolate(x, eps, jnp.array([0.25, 0.5]))
    np.testing.assert_allclose(mid[1], 0.5 * (x[1] + eps[1]), rtol=1e-6)
    # per-frame tau [B, T] broadcasts over the remaining axes
    per = flow.interpolate(x, eps, jnp.array([[0.0, 1.0, 0.5]] * 2))
    np.testing.assert_allclose(per[:, 1], eps[:, 1], rtol=1e-6)
    np.testing.assert_allclose(flow.velocity_target(x, eps), eps - x, rtol=1e-6)


def test_euler_sampler_direction_and_steps():
    g = np.random.default_rng(1)
    x0, eps = (jnp.asarray(g.standard_normal((3, 5, 2)), jnp.float32) for _ in range(2))
    # The straight-line flow's exact velocity eps - x0 takes noise to data in any number of steps.
    out = flow.euler_sample(lambda x, tau: jnp.broadcast_to(eps - x0, x.shape), eps, 4)
    np.testing.assert_allclose(out, x0, atol=1e-6)
    # The visited levels are 1, 0.75, 0.5, 0.25 (dt = 1/4): x_final = noise - sum(tau) / 4.
    taus = jax.jit(lambda n: flow.euler_sample(lambda x, tau: tau[:, None, None] * jnp.ones_like(x), n, 4))(eps)
    np.testing.assert_allclose(taus, eps - 0.625, atol=1e-6)
    np.testing.assert_allclose(flow.euler_taus(4), [1.0, 0.75, 0.5, 0.25])


def test_video_loss_condition_frames_count_but_add_zero():
    g = np.random.default_rng(2)
    x0, eps = g.standard_normal((2, 3, 2, 4, 5)), g.standard_normal((2, 3, 2, 4, 5))
    cond = jnp.array([[1.0, 0.0, 0.0]] * 2)
    velocity = (eps - x0) + 1.0  # error 1 everywhere
    assert float(losses.video_flow_loss(velocity, x0, eps, cond)) == pytest.approx(2 / 3, rel=1e-6)
    assert float(losses.video_flow_loss(velocity, x0, eps, jnp.zeros((2, 3)))) == pytest.approx(1.0, rel=1e-6)
    text = jnp.ones((2, 3, 4))
    np.testing.assert_array_equal(losses.drop_text(text, jnp.array([1.0, 0.0]))[1], 0.0)


def test_masked_mse_ignores_padding():
    pred, target = jnp.zeros((2, 3, 4)), jnp.ones((2, 3, 4))
    mask = jnp.zeros((2, 3, 4)).at[:, :, :2].set(1.0)
    target = target.at[:, :, 2:].set(100.0)  # padded dims carry junk
    assert float(losses.masked_mse(pred, target, mask)) == pytest.approx(1.0)
    assert float(losses.masked_mse(pred, target, jnp.zeros_like(mask))) == 0.0


def test_agra_negative_cosine_and_stop_gradient():
    g = np.random.default_rng(3)
    y = jnp.asarray(g.standard_normal((2, 3, 2, 4, 7)), jnp.float32)
    z = jnp.stack([2.0 * y, -y])  # two aligned layers: parallel and anti-parallel
    assert float(losses.agra_loss(z, y)) == pytest.approx(0.0, abs=1e-6)
    assert float(losses.agra_loss(z[:1], y)) == pytest.approx(-1.0, abs=1e-6)
    # Eq. 7's eps keeps a zero vector finite (cos = 0 there)
    assert float(losses.agra_loss(jnp.zeros((1, *y.shape)), y)) == 0.0
    gz, gy = jax.grad(lambda a, b: losses.agra_loss(a, b), argnums=(0, 1))(z[:1] + 0.3, y)
    assert float(jnp.abs(gz).sum()) > 0 and float(jnp.abs(gy).sum()) == 0.0
    with pytest.raises(ValueError, match="AGRA target shape"):
        losses.agra_loss(z, y[:, :2])
