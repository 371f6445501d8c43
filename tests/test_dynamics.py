"""Tests for `flowplan_jax.dynamics` (kinematic bicycle rollout and inverse)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.dynamics import (
    TRACKED_INVERSE,
    BicycleConfig,
    InverseConfig,
    clip_controls,
    initial_state_from,
    invert_bicycle,
    rollout_bicycle,
    step_bicycle,
)
from flowplan_jax.types import Trajectory

CFG = BicycleConfig()
T = 20


def state(x=0.0, y=0.0, heading=0.0, speed=0.0, accel=0.0, curv=0.0) -> np.ndarray:
    return np.array([x, y, heading, speed, accel, curv], dtype=np.float32)


def const_controls(accel: float, steer: float, n: int = T) -> np.ndarray:
    return np.tile(np.array([accel, steer], dtype=np.float32), (n, 1))


def reference_rollout(s0: np.ndarray, controls: np.ndarray, cfg: BicycleConfig, sub: int = 400):
    """Independent float64 reference: fine sub-stepped integration of the ODE (no closed form)."""
    x, y, th, v = (float(c) for c in s0[:4])
    v = max(v, 0.0)
    h = cfg.dt / sub
    out = [(x, y, th, v)]
    for a, d in np.asarray(controls, dtype=np.float64):
        a = min(max(a, cfg.min_accel), cfg.max_accel)
        d = min(max(d, -cfg.max_steer), cfg.max_steer)
        k = np.tan(d) / cfg.wheelbase
        for _ in range(sub):
            v_new = max(v + a * h, 0.0)
            if v + a * h < 0:  # stops inside the sub-step
                ds = v * v / (2 * -a)
            else:
                ds = 0.5 * (v + v_new) * h
            mid = th + 0.5 * k * ds
            x += ds * np.cos(mid)
            y += ds * np.sin(mid)
            th += k * ds
            v = v_new
        out.append((x, y, th, v))
    return np.array(out)  # (T+1, 4)


def closed_form_np(s0: np.ndarray, controls: np.ndarray, cfg: BicycleConfig) -> np.ndarray:
    """Float64 numpy closed form, for finite differences. Returns (T+1, 4)."""
    x, y, th, v = (np.float64(c) for c in s0[:4])
    out = [(x, y, th, v)]
    for a, d in np.asarray(controls, dtype=np.float64):
        a = np.clip(a, cfg.min_accel, cfg.max_accel)
        d = np.clip(d, -cfg.max_steer, cfg.max_steer)
        v_free = v + a * cfg.dt
        v_new = max(v_free, 0.0)
        ds = v * v / (2 * -a) if v_free < 0 else 0.5 * (v + v_new) * cfg.dt
        dth = np.tan(d) / cfg.wheelbase * ds
        chord = ds * np.sinc(dth / (2 * np.pi))
        x, y = x + chord * np.cos(th + dth / 2), y + chord * np.sin(th + dth / 2)
        th, v = th + dth, v_new
        out.append((x, y, th, v))
    return np.array(out)


def as_array4(traj: Trajectory) -> np.ndarray:
    return np.stack([np.asarray(getattr(traj, f)) for f in ("x", "y", "heading", "speed")], -1)


def test_straight_line_constant_acceleration():
    traj = rollout_bicycle(state(speed=10.0), const_controls(1.5, 0.0))
    t = np.arange(T + 1) * CFG.dt
    np.testing.assert_allclose(traj.x, 10.0 * t + 0.5 * 1.5 * t**2, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(traj.y, 0.0, atol=1e-6)
    np.testing.assert_allclose(traj.heading, 0.0, atol=1e-7)
    np.testing.assert_allclose(traj.speed, 10.0 + 1.5 * t, rtol=1e-6)
    np.testing.assert_allclose(traj.acceleration[1:], 1.5)
    np.testing.assert_allclose(traj.curvature[1:], 0.0)


@pytest.mark.parametrize("steer", [0.2, -0.45])
def test_constant_turn_lies_on_circle(steer):
    v = 8.0
    s0 = state(x=1.0, y=-2.0, heading=0.3, speed=v, accel=0.7, curv=0.01)
    traj = rollout_bicycle(s0, const_controls(0.0, steer))
    radius = CFG.wheelbase / np.tan(steer)  # signed: > 0 turns left
    # Hand-derived: centre at start + R * (-sin h, cos h); angle travelled v t / R.
    phi = v * np.arange(T + 1) * CFG.dt / radius
    x_ref = 1.0 + radius * (np.sin(0.3 + phi) - np.sin(0.3))
    y_ref = -2.0 - radius * (np.cos(0.3 + phi) - np.cos(0.3))
    np.testing.assert_allclose(traj.x, x_ref, atol=2e-5)
    np.testing.assert_allclose(traj.y, y_ref, atol=2e-5)
    np.testing.assert_allclose(traj.heading, 0.3 + phi, atol=1e-5)
    np.testing.assert_allclose(traj.curvature[1:], np.tan(steer) / CFG.wheelbase, rtol=1e-6)
    # Step 0 is copied verbatim, including the measured acceleration and curvature.
    np.testing.assert_array_equal(np.asarray(traj.stack()[0]), s0)


def test_matches_fine_integration_with_stops():
    rng = np.random.default_rng(0)
    controls = np.stack([rng.uniform(-9, 5, T), rng.uniform(-0.7, 0.7, T)], -1).astype(np.float32)
    controls[8:12, 0] = -9.0  # clipped to -8: stops mid-step, then stands
    s0 = state(x=3.0, y=1.0, heading=-0.5, speed=4.0)
    traj = rollout_bicycle(s0, controls)
    ref = reference_rollout(s0, controls, CFG)
    assert ref[:, 3].min() == 0.0  # the sequence does stop somewhere
    np.testing.assert_allclose(as_array4(traj), ref, atol=2e-4)


def test_zero_speed_stays_put():
    for accel in (0.0, -5.0):
        traj = rollout_bicycle(state(x=2.0, y=3.0, heading=1.0), const_controls(accel, 0.5))
        np.testing.assert_allclose(traj.x, 2.0)
        np.testing.assert_allclose(traj.y, 3.0)
        np.testing.assert_allclose(traj.heading, 1.0)
        np.testing.assert_allclose(traj.speed, 0.0)


def test_braking_never_reverses():
    traj = rollout_bicycle(state(speed=3.0), const_controls(-8.0, 0.0))
    assert np.all(np.asarray(traj.speed) >= 0.0)
    assert np.all(np.diff(np.asarray(traj.x)) >= 0.0)
    # Stops after 3^2 / (2 * 8) m and stays there.
    np.testing.assert_allclose(traj.x[-1], 9.0 / 16.0, rtol=1e-6)
    # Controls beyond the bounds act as the bound.
    over = rollout_bicycle(state(speed=3.0), const_controls(-30.0, 0.0))
    np.testing.assert_allclose(over.x, traj.x)


def test_clip_controls_bounds():
    u = np.array([[10.0, 2.0], [-10.0, -2.0], [1.0, 0.1]], dtype=np.float32)
    np.testing.assert_allclose(clip_controls(u, CFG), [[4.0, 0.6], [-8.0, -0.6], [1.0, 0.1]])


def test_batched_equals_loop():
    rng = np.random.default_rng(1)
    b1, b2 = 3, 2
    s0 = np.zeros((b1, b2, 6), np.float32)
    s0[..., :4] = rng.normal(size=(b1, b2, 4))
    s0[..., 3] = rng.uniform(0, 15, (b1, b2))
    u = np.stack([rng.uniform(-6, 3, (b1, b2, T)), rng.uniform(-0.4, 0.4, (b1, b2, T))], -1)
    u = u.astype(np.float32)
    traj = rollout_bicycle(s0, u)
    assert traj.x.shape == (b1, b2, T + 1)
    for i in range(b1):
        for j in range(b2):
            ref = closed_form_np(s0[i, j], u[i, j], CFG)
            np.testing.assert_allclose(as_array4(traj[i, j]), ref, rtol=1e-5, atol=1e-4)


def test_step_bicycle_equals_one_step_rollout():
    # The scan-free step against a one-step rollout (itself checked against hand-derived
    # motion and fine integration above), out-of-bound controls and a stop included.
    key_s, key_u = jax.random.split(jax.random.key(3))
    state = jax.random.normal(key_s, (64, 6)) * jnp.array([5.0, 5.0, 2.0, 6.0, 1.0, 0.05])
    state = state.at[:, 3].set(jnp.abs(state[:, 3]))
    control = jax.random.normal(key_u, (64, 2)) * jnp.array([8.0, 0.8])
    control = control.at[0].set(jnp.array([-8.0, 0.0])).at[1].set(jnp.array([9.0, 1.5]))
    state = state.at[0, 3].set(0.3)  # stops within the step
    ref = initial_state_from(rollout_bicycle(state, control[:, None, :]), -1)
    np.testing.assert_allclose(step_bicycle(state, control), ref, rtol=1e-6, atol=1e-6)


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(2)
    s0 = state(speed=6.0, heading=0.2)
    u = np.stack([rng.uniform(-2, 2, 8), rng.uniform(-0.3, 0.3, 8)], -1).astype(np.float32)
    # Also a step where the car stops mid-step (the v^2 / 2|a| branch).
    u[5, 0] = -7.5
    w = rng.normal(size=(9, 4))

    def loss_jax(controls, s):
        tr = rollout_bicycle(s, controls)
        return jnp.sum(jnp.stack([tr.x, tr.y, tr.heading, tr.speed], -1) * w)

    g_u, g_s = jax.grad(loss_jax, argnums=(0, 1))(jnp.asarray(u), jnp.asarray(s0))
    eps = 1e-6
    fd = np.zeros(u.shape)
    for idx in np.ndindex(u.shape):
        up, um = u.astype(np.float64), u.astype(np.float64)
        up[idx] += eps
        um[idx] -= eps
        diff = np.sum(closed_form_np(s0, up, CFG) * w) - np.sum(closed_form_np(s0, um, CFG) * w)
        fd[idx] = diff / (2 * eps)
    np.testing.assert_allclose(g_u, fd, rtol=2e-3, atol=2e-3)
    fd_v = (
        np.sum(closed_form_np(s0 + [0, 0, 0, eps, 0, 0], u, CFG) * w)
        - np.sum(closed_form_np(s0 - [0, 0, 0, eps, 0, 0], u, CFG) * w)
    ) / (2 * eps)
    np.testing.assert_allclose(g_s[3], fd_v, rtol=2e-3)


def test_gradients_finite_at_zero_speed():
    def loss(controls):
        tr = rollout_bicycle(jnp.zeros(6), controls)
        return jnp.sum(tr.x**2 + tr.y + tr.heading + tr.speed)

    g = jax.grad(loss)(jnp.asarray(const_controls(-1.0, 0.0, 5)))
    assert np.all(np.isfinite(g))


def test_rollout_jit_does_not_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(s, u):
        return rollout_bicycle(s, u)

    chex.clear_trace_counter()
    s0 = jnp.asarray(state(speed=5.0))
    f(s0, jnp.zeros((T, 2)))
    f(s0 + 1.0, jnp.ones((T, 2)))  # same shapes: no retrace (assert_max_traces raises)


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="initial_state"):
        rollout_bicycle(jnp.zeros(4), jnp.zeros((T, 2)))
    with pytest.raises(ValueError, match="controls"):
        rollout_bicycle(jnp.zeros(6), jnp.zeros((T, 3)))
    with pytest.raises(ValueError, match="batch shape"):
        rollout_bicycle(jnp.zeros((2, 6)), jnp.zeros((3, T, 2)))
    with pytest.raises(ValueError, match="wheelbase"):
        BicycleConfig(wheelbase=0.0)
    with pytest.raises(ValueError, match="states"):
        invert_bicycle(jnp.zeros((T, 4)))


@pytest.fixture(scope="module")
def invert_jit():
    return jax.jit(invert_bicycle, static_argnums=(1, 2))


def _random_plans(seed: int, n: int):
    rng = np.random.default_rng(seed)
    s0 = np.zeros((n, 6), np.float32)
    s0[:, 2] = rng.uniform(-np.pi, np.pi, n)
    s0[:, 3] = rng.uniform(2, 20, n)
    u = np.stack([rng.uniform(-3, 2, (n, T)), rng.uniform(-0.15, 0.15, (n, T))], -1)
    return s0, u.astype(np.float32)


def test_inverse_forward_round_trip(invert_jit):
    s0, u = _random_plans(3, 16)
    traj = rollout_bicycle(s0, u)
    u_hat = invert_jit(traj, CFG, InverseConfig())
    assert u_hat.shape == (16, T, 2)
    re = rollout_bicycle(initial_state_from(traj, 0), u_hat)
    pos_err = np.hypot(re.x - traj.x, re.y - traj.y)
    assert pos_err.max() < 1e-3
    np.testing.assert_allclose(u_hat, u, atol=2e-3)
    # With every prior off, the inverse is exact to float32 precision.
    exact = InverseConfig(control_weight=0.0, standstill_weight=0.0)
    u_exact = invert_jit(traj, CFG, exact)
    re = rollout_bicycle(initial_state_from(traj, 0), u_exact)
    assert np.hypot(re.x - traj.x, re.y - traj.y).max() < 1e-4
    np.testing.assert_allclose(u_exact, u, atol=2e-4)


def test_inverse_noisy_track_and_stopped_car(invert_jit):
    s0, u = _random_plans(4, 8)
    s0[0, 3] = 0.0
    u[0, :, 0] = 0.0  # car 0 stands still the whole time
    s0[1, 3] = 2.0
    u[1, :, 0] = -4.0  # car 1 stops after 0.5 s
    clean = rollout_bicycle(s0, u)
    rng = np.random.default_rng(5)
    sigma = 0.05  # m, video-tracking noise
    noisy = Trajectory(
        x=clean.x + sigma * rng.normal(size=clean.x.shape).astype(np.float32),
        y=clean.y + sigma * rng.normal(size=clean.y.shape).astype(np.float32),
        heading=clean.heading + 0.01 * rng.normal(size=clean.x.shape).astype(np.float32),
        speed=jnp.maximum(clean.speed + 0.1 * rng.normal(size=clean.x.shape), 0.0),
        acceleration=clean.acceleration,
        curvature=clean.curvature,
    )
    u_hat = invert_jit(noisy, CFG, InverseConfig())
    assert np.all(np.isfinite(u_hat))
    re = rollout_bicycle(initial_state_from(noisy, 0), u_hat)
    # Per-axis noise sigma -> 2-D rms sqrt(2) sigma against the noisy log; the re-roll should
    # not fit the noise much beyond that, and must stay within sigma of the clean track.
    err = np.hypot(re.x - noisy.x, re.y - noisy.y)
    assert np.sqrt(np.mean(err**2)) < 1.2 * np.sqrt(2) * sigma
    err_clean = np.hypot(re.x - clean.x, re.y - clean.y)
    assert np.sqrt(np.mean(err_clean**2)) < sigma
    # The standing car stays (almost) put and does not steer to chase the noise.
    assert np.max(np.hypot(re.x[0] - re.x[0, 0], re.y[0] - re.y[0, 0])) < 3 * sigma
    assert np.max(np.abs(u_hat[0, :, 1])) < 0.01
    # Without noise, a standing car gets no steering and no speed at all.
    u_clean = invert_jit(clean, CFG, InverseConfig())
    assert np.all(np.isfinite(u_clean))
    np.testing.assert_allclose(u_clean[0, :, 1], 0.0, atol=1e-4)
    re_clean = rollout_bicycle(initial_state_from(clean, 0), u_clean)
    np.testing.assert_allclose(re_clean.speed[0], 0.0, atol=1e-4)
    np.testing.assert_allclose(re_clean.x[1:], clean.x[1:], atol=2e-3)
    np.testing.assert_allclose(re_clean.y[1:], clean.y[1:], atol=2e-3)


def _tracked(clean: Trajectory, seed: int, sigma_xy: float, sigma_heading: float) -> Trajectory:
    rng = np.random.default_rng(seed)
    shape = clean.x.shape
    return Trajectory(
        x=clean.x + sigma_xy * rng.normal(size=shape).astype(np.float32),
        y=clean.y + sigma_xy * rng.normal(size=shape).astype(np.float32),
        heading=clean.heading + sigma_heading * rng.normal(size=shape).astype(np.float32),
        speed=jnp.maximum(clean.speed + 0.1 * rng.normal(size=shape), 0.0),
        acceleration=clean.acceleration,
        curvature=clean.curvature,
    )


def test_tracked_inverse_does_not_steer_a_slow_straight_car_to_chase_noise(invert_jit):
    """Slow (1.2-3.5 m/s) straight driving, tracked with 5 cm / 0.03 rad noise: the
    data-default inverse fades its standstill prior out at 1 m/s and steers to the bound to
    match the heading jitter; TRACKED_INVERSE keeps the last steering (the planner's
    initial curvature) near 0 and the re-roll as close to the clean track."""
    n = 16
    s0 = np.zeros((n, 6), np.float32)
    s0[:, 3] = np.linspace(1.2, 3.5, n)
    clean = rollout_bicycle(s0, np.zeros((n, T, 2), np.float32))
    noisy = _tracked(clean, 0, 0.05, 0.03)
    last = {}
    for name, inverse in (("default", InverseConfig()), ("tracked", TRACKED_INVERSE)):
        u = np.asarray(invert_jit(noisy, CFG, inverse))
        assert np.all(np.isfinite(u))
        last[name] = np.percentile(np.abs(u[:, -1, 1]), 90)
        re = rollout_bicycle(initial_state_from(noisy, 0), u)
        err = np.hypot(re.x - clean.x, re.y - clean.y)
        assert np.sqrt(np.mean(err**2)) < 0.05  # within the 5 cm tracking noise
    assert last["default"] > 0.3  # the chase this config exists to stop
    assert last["tracked"] < 0.05


def test_tracked_inverse_keeps_a_real_low_speed_turn(invert_jit):
    """A constant 0.3 rad turn at 2.5-6 m/s (32-76 degrees of heading in 2 s) is motion, not
    noise: TRACKED_INVERSE still recovers most of the steering and the path."""
    s0 = np.zeros((4, 6), np.float32)
    s0[:, 3] = [2.5, 3.5, 4.5, 6.0]
    u = np.zeros((4, T, 2), np.float32)
    u[..., 1] = 0.3
    clean = rollout_bicycle(s0, u)
    noisy = _tracked(clean, 1, 0.03, 0.01)
    u_hat = np.asarray(invert_jit(noisy, CFG, TRACKED_INVERSE))
    re = rollout_bicycle(initial_state_from(noisy, 0), u_hat)
    end_err = np.hypot(re.x[:, -1] - clean.x[:, -1], re.y[:, -1] - clean.y[:, -1])
    assert np.all(end_err < 0.15)
    assert np.all(u_hat[..., 1].mean(axis=1) > 0.22)
    # Above the prior's 5 m/s fade-out the two inverses agree exactly.
    u_default = np.asarray(invert_jit(noisy, CFG, InverseConfig()))
    np.testing.assert_allclose(u_hat[3], u_default[3], atol=1e-6)


@pytest.mark.parametrize("inverse", [InverseConfig(), TRACKED_INVERSE], ids=["default", "tracked"])
def test_inverse_on_real_ngsim_tracks(data_dir, invert_jit, inverse):
    """Re-roll error on logged NGSIM windows (2 s, 1 s stride) of one US-101 and one
    Lankershim file. Logged speeds/positions are noisy and sometimes beyond the bicycle's
    bounds (e.g. +9 m/s^2), so the bound is on the median and the 95th percentile."""
    from flowplan_jax.data.commonroad import read_recording

    wins = []
    for pattern in ("USA_US101-*.xml", "USA_Lanker-*.xml"):
        rec = read_recording(sorted(data_dir.glob(pattern))[0])
        for tr in rec.vehicles.values():
            if not tr.is_contiguous:
                continue
            for s in range(0, tr.num_steps - T, 10):
                sl = slice(s, s + T + 1)
                wins.append(np.stack([tr.x[sl] - tr.x[s], tr.y[sl] - tr.y[s],
                                      np.unwrap(tr.orientation[sl]), tr.velocity[sl]], -1))
    wins = np.asarray(wins[:256], np.float32)
    assert len(wins) >= 100
    zeros = np.zeros(wins.shape[:2], np.float32)
    traj = Trajectory(wins[..., 0], wins[..., 1], wins[..., 2], wins[..., 3], zeros, zeros)
    u = invert_jit(traj, CFG, inverse)
    assert np.all(np.isfinite(u))
    re = rollout_bicycle(initial_state_from(traj, 0), u)
    err = np.hypot(re.x - traj.x, re.y - traj.y)
    assert np.median(err[:, -1]) < 0.05  # m, after 2 s
    assert np.percentile(err[:, -1], 95) < 0.4
    assert np.sqrt(np.mean(err**2)) < 0.15


def test_rollout_gradient_finite_for_a_standing_car_with_near_zero_steering():
    """A standing car whose plan brakes, then pulls away, with a steering of 6.7e-20 rad (what
    a frozen decoder steering of a car whose recovered steering is ~0 gives): jnp.sinc's
    derivative at the resulting tiny heading change was -inf, and the rollout's gradient NaN
    (the sigma-VAE's position loss then skipped its steps). The gradient must be finite and
    agree with central differences of the acceleration controls in float64 terms."""
    accel = np.array([-0.1028, -0.2262, -0.198, 0.4699, 0.3542, 1.2475, -0.6972, 0.45],
                     np.float32)
    controls = np.stack([accel, np.full_like(accel, 6.667908e-20)], -1)[None]
    s0 = jnp.zeros((1, 6), jnp.float32)

    def end_x(u):
        tr = rollout_bicycle(s0, u)
        return jnp.sum(tr.x) + jnp.sum(tr.y) + jnp.sum(tr.heading) + jnp.sum(tr.speed)

    grad = np.asarray(jax.grad(end_x)(jnp.asarray(controls)))
    assert np.all(np.isfinite(grad))
    eps = 1e-2
    for t in (3, 5, 7):  # moving steps: central differences of the acceleration
        up, dn = controls.copy(), controls.copy()
        up[0, t, 0] += eps
        dn[0, t, 0] -= eps
        fd = (float(end_x(jnp.asarray(up))) - float(end_x(jnp.asarray(dn)))) / (2 * eps)
        assert grad[0, t, 0] == pytest.approx(fd, rel=2e-2, abs=1e-4)
