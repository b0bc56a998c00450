"""Tests of guidance.model, guidance.qp and guidance.mpc against independent oracles.

Oracles: hand-derived model derivatives, the closed-form solution of a linear channel, the
KKT conditions of a QP, a backward Riccati recursion written here in numpy (finite-horizon
LQR), closed-loop convergence to the equilibrium worked out by hand, IPOPT as a second solver
of the same problem, and constraints checked on the closed loop. No timing assertions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guidance import AxisResponse, MpcConfig, MpcReference, MpcWeights, PipeMpc, ReducedModel
from guidance.mpc import move_blocks
from guidance.qp import solve_qp

REF = MpcReference(standoff_m=1.5, speed_mps=0.3)
X0_OFFSET = np.array([0.5, 1.2, 0.2, 0.0, 0.0, 0.0, 0.0])
FIRST_ORDER = ReducedModel.first_order((0.6, 0.6, 0.5, 0.4))


def closed_loop(
    mpc: PipeMpc,
    x0: np.ndarray,
    ref: MpcReference,
    steps: int,
    disturbance: np.ndarray | None = None,
    **kw: float,
) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """Simulate the MPC on its own numpy model; returns states (steps+1, 7), inputs (steps, 4)."""
    xs = [np.asarray(x0, dtype=float)]
    us: list[np.ndarray] = []
    ok: list[bool] = []
    u_prev = np.zeros(4)
    slope = float(kw.get("tan_slope", 0.0))
    for _ in range(steps):
        res = mpc.solve(xs[-1], u_prev, ref, disturbance, **kw)
        ok.append(res.success)
        us.append(res.u_cmd)
        u_prev = res.u_cmd
        xs.append(mpc.model.step(xs[-1], res.u_cmd, disturbance=disturbance, tan_slope=slope))
    return np.array(xs), np.array(us), ok


# --------------------------------------------------------------------------- model


def test_model_rhs_matches_hand_derivatives() -> None:
    model = ReducedModel(
        surge=AxisResponse(0.5, gain=1.1, quadratic=2.0),
        sway=AxisResponse(0.6),
        heave=AxisResponse(0.5),
        yaw=AxisResponse(0.4, gain=0.9),
    )
    x = np.array([0.3, 1.0, math.pi / 2, 0.4, 0.1, -0.2, 0.05])
    uc = np.array([0.6, 0.0, 0.1, 0.2])
    dist = [0.01, -0.02, 0.003, 0.1, 0.0, 0.0, -0.01]
    dx = model.rhs(x, uc, disturbance=dist, tan_slope=0.5)
    u_abs = math.sqrt(0.4**2 + 1e-6)  # the smoothed |u|
    # d' = u sin + v cos ; h' = -w + tan_phi (u cos - v sin) ; psi' = r ; then the lags.
    expected = [
        0.4 + 0.01,
        0.2 + 0.5 * (0.0 - 0.1) - 0.02,
        0.05 + 0.003,
        (1.1 * 0.6 - 0.4) / 0.5 - 2.0 * 0.4 * u_abs + 0.1,
        (0.0 - 0.1) / 0.6,
        (0.1 + 0.2) / 0.5,
        (0.9 * 0.2 - 0.05) / 0.4 - 0.01,
    ]
    np.testing.assert_allclose(dx, expected, rtol=0, atol=1e-15)


def test_steady_command_holds_the_velocity() -> None:
    model = ReducedModel()  # the identified defaults, with gain and quadratic damping
    vel = np.array([0.4, -0.1, 0.05, 0.02])
    drift = np.array([0.0, 0.0, 0.0, 0.02, -0.01, 0.0, 0.005])
    uc = model.steady_command(vel, drift)
    x = np.concatenate([[0.0, 1.5, 0.0], vel])
    np.testing.assert_allclose(model.rhs(x, uc, drift)[3:], 0.0, atol=1e-12)


def test_numpy_step_equals_casadi_rk4() -> None:
    model = ReducedModel()
    F = model.discrete_function()
    rng = np.random.default_rng(1234)
    for _ in range(20):
        x = rng.normal(size=7)
        uc = rng.normal(size=4)
        dist = rng.normal(scale=0.1, size=7)
        slope = float(rng.normal(scale=0.5))
        x_ca = np.asarray(F(x, uc, dist, slope)).reshape(-1)
        step = model.step(x, uc, disturbance=dist, tan_slope=slope)
        np.testing.assert_allclose(step, x_ca, atol=1e-13)


def test_linear_channel_matches_exact_discretisation() -> None:
    # The heave channel of a first-order model is linear: h' = -w, w' = (wc - w)/tau. From
    # h = 0, w = 0 under a constant wc: w = wc(1 - e^{-t/tau}), h = -wc (t - tau(1 - e^{-t/tau})).
    model = FIRST_ORDER
    x = np.zeros(7)
    wc = 0.2
    for _ in range(30):
        x = model.step(x, [0.0, 0.0, wc, 0.0])
    t, tau = 3.0, model.heave.tau_s
    assert x[5] == pytest.approx(wc * (1 - math.exp(-t / tau)), abs=1e-6)
    assert x[1] == pytest.approx(-wc * (t - tau * (1 - math.exp(-t / tau))), abs=1e-6)


def test_slope_row_is_exact_for_a_sloping_pipe() -> None:
    # Flying level at u along a pipe that descends at tan_phi = 0.3: the height above it grows
    # by 0.3 u t (the pipe top falls away underneath).
    model = FIRST_ORDER
    x = np.array([0.0, 1.5, 0.0, 0.4, 0.0, 0.0, 0.0])
    for _ in range(50):
        x = model.step(x, [0.4, 0.0, 0.0, 0.0], tan_slope=0.3)
    assert x[1] == pytest.approx(1.5 + 0.3 * 0.4 * 5.0, abs=1e-9)


def test_model_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="tau_s"):
        AxisResponse(tau_s=0.0)
    with pytest.raises(ValueError, match="quadratic"):
        AxisResponse(tau_s=0.3, quadratic=-1.0)
    with pytest.raises(ValueError, match="x must have 7"):
        ReducedModel().step(np.zeros(6), np.zeros(4))


# ------------------------------------------------------------------------------ QP


def _kkt_residual(H, g, A, lb, ub, res) -> float:
    z, lam = res.z, res.lam
    v = A @ z
    stat = np.max(np.abs(H @ z + g - A.T @ lam), initial=0.0)
    prim = max(np.max(lb - v, initial=0.0), np.max(v - ub, initial=0.0), 0.0)
    # Sign and complementarity: lam > 0 only on an active lower bound, < 0 on an upper one.
    comp = np.max(np.abs(lam * np.where(lam > 0, v - lb, np.where(lam < 0, ub - v, 0.0))),
                  initial=0.0)  # fmt: skip
    return float(max(stat, prim, comp))


def test_qp_solutions_satisfy_kkt() -> None:
    rng = np.random.default_rng(7)
    solved = 0
    for _ in range(150):
        n, m = int(rng.integers(2, 25)), int(rng.integers(0, 30))
        Msq = rng.normal(size=(n + 2, n))
        H = Msq.T @ Msq + 0.1 * np.eye(n)
        g = 3.0 * rng.normal(size=n)
        A = rng.normal(size=(m, n))
        lb = rng.normal(size=m) - 1.0
        ub = lb + rng.uniform(0.0, 2.0, m)
        lb[rng.random(m) < 0.2] = -np.inf
        ub[rng.random(m) < 0.2] = np.inf
        res = solve_qp(H, g, A, lb, ub)
        if res.success:
            solved += 1
            scale = 1.0 + float(np.max(np.abs(H @ res.z))) + float(np.max(np.abs(g)))
            assert _kkt_residual(H, g, A, lb, ub, res) < 1e-8 * scale
        else:
            assert res.status == "infeasible"
    assert solved > 60


def test_qp_reports_infeasible_and_not_convex_without_raising() -> None:
    A = np.array([[1.0, 0.0], [1.0, 0.0]])
    res = solve_qp(np.eye(2), np.zeros(2), A, np.array([1.0, -np.inf]), np.array([np.inf, 0.0]))
    assert res.success is False and res.status == "infeasible"
    res = solve_qp(-np.eye(2), np.zeros(2), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    assert res.status == "not_convex"
    res = solve_qp(np.eye(2), np.array([np.nan, 0.0]), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    assert res.status == "invalid_input"


def test_qp_equality_and_box_by_hand() -> None:
    # min (z1^2 + z2^2)/2 - z1 - z2  s.t. z1 + z2 = 1, z1 <= 0.2: z = (0.2, 0.8).
    A = np.array([[1.0, 1.0], [1.0, 0.0]])
    res = solve_qp(np.eye(2), -np.ones(2), A, np.array([1.0, -np.inf]), np.array([1.0, 0.2]))
    assert res.success
    np.testing.assert_allclose(res.z, [0.2, 0.8], atol=1e-12)
    assert set(res.active) == {0, 1}


def test_qp_warm_start_gives_the_same_solution() -> None:
    rng = np.random.default_rng(3)
    for _ in range(40):
        n, m = 10, 15
        Msq = rng.normal(size=(n + 2, n))
        H, g = Msq.T @ Msq + np.eye(n), 3.0 * rng.normal(size=n)
        A = rng.normal(size=(m, n))
        lb, ub = -np.ones(m), np.ones(m)
        first = solve_qp(H, g, A, lb, ub)
        g2 = g + 0.05 * rng.normal(size=n)
        cold = solve_qp(H, g2, A, lb, ub)
        warm = solve_qp(H, g2, A, lb, ub, warm_active=first.active_sides)
        assert cold.success and warm.success
        np.testing.assert_allclose(warm.z, cold.z, atol=1e-10)
        assert warm.iterations <= cold.iterations


# ----------------------------------------------------------------------- closed loop


def test_move_blocks_cover_the_horizon() -> None:
    assert move_blocks(20, 8) == (1, 1, 1, 2, 3, 3, 4, 5)
    for n in (5, 20, 40):
        for m in range(1, n + 1):
            b = move_blocks(n, m)
            assert len(b) == m and sum(b) == n and min(b) >= 1
            assert list(b) == sorted(b)  # short first, long last
    with pytest.raises(ValueError):
        move_blocks(10, 11)


@pytest.mark.parametrize("moves", [8, None])
def test_closed_loop_converges_to_reference(moves: int | None) -> None:
    mpc = PipeMpc(MpcConfig(input_moves=moves))
    xs, us, ok = closed_loop(mpc, X0_OFFSET, REF, steps=200)  # 20 s
    assert all(ok)
    x_end = xs[-1]
    assert abs(x_end[0]) < 0.01
    assert abs(x_end[1] - REF.standoff_m) < 0.01
    assert abs(x_end[2]) < 0.01
    assert abs(x_end[3] - REF.speed_mps) < 0.01
    # Equilibrium by hand: surge held by the model's steady command for 0.3 m/s.
    assert us[-1][0] == pytest.approx(mpc.model.steady_command([0.3, 0, 0, 0])[0], abs=2e-3)
    assert mpc.failures == 0


def test_closed_loop_respects_input_and_rate_limits() -> None:
    rate = (0.03, 0.03, 0.02, 0.02)
    cfg = MpcConfig(rate_max_per_step=rate)
    mpc = PipeMpc(cfg)
    umax = np.asarray(cfg.input_max)
    u_prev = np.zeros(4)
    x = X0_OFFSET.copy()
    for _ in range(150):
        res = mpc.solve(x, u_prev, REF)
        assert res.success, res.status
        assert np.all(np.abs(res.u_cmd) <= umax)
        assert np.all(np.abs(res.u_plan) <= umax + 1e-9)
        assert np.all(np.abs(res.u_cmd - u_prev) <= np.asarray(rate) + 1e-9)
        assert np.all(np.abs(np.diff(res.u_plan, axis=0)) <= np.asarray(rate) + 1e-9)
        assert res.u_plan.shape == (20, 4) and res.x_plan.shape == (21, 7)
        np.testing.assert_allclose(res.x_plan[0], x, atol=1e-12)
        u_prev = res.u_cmd
        x = mpc.model.step(x, res.u_cmd)
    assert abs(x[0]) < 0.05 and abs(x[1] - REF.standoff_m) < 0.05


def test_soft_clearance_recovers_from_below_minimum() -> None:
    # Start 0.3 m above the pipe top, under min_clearance 0.5 m: the soft constraint keeps the
    # problem feasible and the vehicle climbs above the limit.
    mpc = PipeMpc(MpcConfig(min_clearance_m=0.5))
    x0 = np.array([0.0, 0.3, 0.0, 0.3, 0.0, 0.0, 0.0])
    xs, us, ok = closed_loop(mpc, x0, MpcReference(standoff_m=0.6, speed_mps=0.3), steps=60)
    assert all(ok)
    assert us[0][2] < 0.0  # w is positive down: climbing needs w_cmd < 0
    assert np.all(xs[20:, 1] >= 0.5 - 1e-3)


def test_clearance_holds_in_closed_loop_against_a_low_standoff_reference() -> None:
    # The reference asks for 0.4 m above the pipe, the clearance constraint for 0.7 m: the
    # constraint wins all along the closed loop (within the linearisation's 1 mm).
    mpc = PipeMpc(MpcConfig(min_clearance_m=0.7))
    x0 = np.array([0.2, 1.5, 0.0, 0.3, 0.0, 0.0, 0.0])
    xs, _, ok = closed_loop(mpc, x0, MpcReference(standoff_m=0.4, speed_mps=0.3), steps=150)
    assert all(ok)
    assert np.min(xs[:, 1]) >= 0.7 - 2e-3
    assert xs[-1][1] == pytest.approx(0.7, abs=5e-3)


def test_forward_clearance_stops_the_vehicle_short_of_an_obstacle() -> None:
    # An obstacle 2.0 m ahead of the start with 0.5 m minimum clearance: the vehicle may
    # advance 1.5 m. Re-posed every tick with the room left, the closed loop stops within it.
    mpc = PipeMpc()
    x = np.array([0.0, 1.5, 0.0, 0.3, 0.0, 0.0, 0.0])
    u_prev = np.zeros(4)
    advanced = 0.0
    for _ in range(150):
        res = mpc.solve(x, u_prev, REF, forward_room_m=max(1.5 - advanced, 0.0))
        assert res.success, res.status
        u_prev = res.u_cmd
        x_next = mpc.model.step(x, res.u_cmd)
        advanced += 0.05 * (x[3] + x_next[3])  # trapezoid over the 0.1 s step
        x = x_next
    assert advanced <= 1.5 + 0.02
    assert advanced > 1.2  # it did not stop far too early either
    assert abs(x[3]) < 0.02


def test_known_drift_is_compensated_without_offset() -> None:
    dist = np.array([0.05, -0.03, 0.01, 0.02, -0.01, 0.0, 0.0])  # a current, a bend, biases
    mpc = PipeMpc()
    xs, us, ok = closed_loop(mpc, X0_OFFSET, REF, steps=200, disturbance=dist)
    assert all(ok)
    x_end = xs[-1]
    assert abs(x_end[0]) < 0.01 and abs(x_end[1] - REF.standoff_m) < 0.01
    # Equilibrium by hand: v = -drift_d, w = drift_h, r = -drift_psi.
    assert x_end[4] == pytest.approx(-0.05, abs=2e-3)
    assert x_end[5] == pytest.approx(-0.03, abs=2e-3)
    assert x_end[6] == pytest.approx(-0.01, abs=2e-3)


def test_steep_riser_is_climbed_at_the_mission_speed_along_its_axis() -> None:
    # A riser rising 35 deg ahead (tan_phi < 0: the pipe comes up toward the vehicle). To hold
    # the height the vehicle must climb at tan(35 deg) times its horizontal speed, and the
    # horizontal speed is the mission speed times cos(35 deg).
    slope = -math.tan(math.radians(35.0))
    mpc = PipeMpc()
    x0 = np.array([0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    xs, _, ok = closed_loop(mpc, x0, REF, steps=200, tan_slope=slope)
    assert all(ok)
    assert xs[-1][1] == pytest.approx(1.5, abs=0.01)
    assert xs[-1][3] == pytest.approx(0.3 * math.cos(math.radians(35.0)), abs=0.01)
    assert xs[-1][5] == pytest.approx(slope * xs[-1][3], abs=0.01)  # w < 0: climbing


# ------------------------------------------------------------------------ LQR oracle


def _linear_rk4(model: ReducedModel, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact RK4 discretisation of the first-order model linearised at psi_e = 0, u = speed."""
    tu, tv, tw, tr = model.taus_s
    A = np.zeros((7, 7))
    A[0, 2] = speed  # d/dpsi of u sin(psi) + v cos(psi)
    A[0, 4] = 1.0  # d/dv
    A[1, 5] = -1.0
    A[2, 6] = 1.0
    A[3:, 3:] = -np.diag([1 / tu, 1 / tv, 1 / tw, 1 / tr])
    B = np.zeros((7, 4))
    B[3:, :] = np.diag([1 / tu, 1 / tv, 1 / tw, 1 / tr])
    h = model.dt_s
    M = h * A
    I7 = np.eye(7)
    M2 = M @ M
    M3 = M2 @ M
    Ad = I7 + M + M2 / 2 + M3 / 6 + M3 @ M / 24
    Bd = h * (I7 + M / 2 + M2 / 6 + M3 / 24) @ B
    return Ad, Bd


def _riccati_first_gain(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P_N: np.ndarray, N: int
) -> tuple[np.ndarray, np.ndarray]:
    """Backward Riccati recursion; returns (K_0, P_0)."""
    P = P_N
    K = np.zeros((B.shape[1], A.shape[0]))
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
        P = 0.5 * (P + P.T)
    return K, P


def _dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    P = Q.copy()
    for _ in range(20000):
        _, P_new = _riccati_first_gain(A, B, Q, R, P, 1)
        if np.max(np.abs(P_new - P)) < 1e-13 * max(1.0, float(np.max(np.abs(P)))):
            return P_new
        P = P_new
    raise AssertionError("Riccati iteration did not converge")


@pytest.mark.parametrize("solver", ["gn-qp", "ipopt"])
@pytest.mark.parametrize("terminal", ["dare", "scaled_stage"])
def test_first_input_equals_lqr_gain(terminal: str, solver: str) -> None:
    weights = MpcWeights(
        cross_track=8.0,
        standoff=6.0,
        heading=3.0,
        speed=2.0,
        input=(1.0, 2.0, 1.5, 0.5),
        input_rate=(0.0, 0.0, 0.0, 0.0),  # plain LQR has no rate term
    )
    big = 1e3  # all constraints inactive
    cfg = MpcConfig(
        weights=weights,
        u_max_mps=big,
        v_max_mps=big,
        w_max_mps=big,
        r_max_radps=big,
        min_clearance_m=-big,
        input_moves=None,  # LQR has one free input per step
        solver=solver,  # type: ignore[arg-type]
        tol=1e-13,
        nlp_tol=1e-12,
        max_iter=100,
    )
    ref = MpcReference(standoff_m=1.5, speed_mps=0.3)
    model = FIRST_ORDER
    A, B = _linear_rk4(model, ref.speed_mps)
    Q = np.diag([8.0, 6.0, 3.0, 2.0, 0.0, 0.0, 0.0])
    R = np.diag([1.0, 2.0, 1.5, 0.5])
    P_N = _dare(A, B, Q, R) if terminal == "dare" else 3.0 * Q + 0.1 * np.eye(7)
    K0, _ = _riccati_first_gain(A, B, Q, R, P_N, cfg.horizon_steps)
    if terminal == "dare":
        # With the stationary Riccati solution as terminal cost, K_0 is the infinite-horizon
        # gain (a sanity check of the oracle itself).
        K_inf, _ = _riccati_first_gain(A, B, Q, R, P_N, 1)
        np.testing.assert_allclose(K0, K_inf, rtol=1e-9, atol=1e-12)

    x_eq = np.array([0.0, ref.standoff_m, 0.0, ref.speed_mps, 0.0, 0.0, 0.0])
    u_eq = np.array([ref.speed_mps, 0.0, 0.0, 0.0])
    direction = np.array([1.0, -0.7, 0.5, 0.3, -0.2, 0.4, -0.6])
    eps = 1e-3

    def first_input(sign: float) -> np.ndarray:
        mpc = PipeMpc(cfg, model, P_terminal=P_N)
        res = mpc.solve(x_eq + sign * eps * direction, u_eq, ref)
        assert res.success, res.status
        return res.u_cmd

    # The NLP equals the LQR problem up to second-order terms of the nonlinearity
    # (u sin psi, v cos psi); the central difference cancels them, leaving O(eps^3).
    du = 0.5 * (first_input(+1.0) - first_input(-1.0))
    du_lqr = -K0 @ (eps * direction)
    np.testing.assert_allclose(du, du_lqr, rtol=0, atol=1e-6 * np.max(np.abs(du_lqr)))
    # And the MPC is at the equilibrium: the first input at zero offset is u_eq.
    mpc = PipeMpc(cfg, model, P_terminal=P_N)
    np.testing.assert_allclose(mpc.solve(x_eq, u_eq, ref).u_cmd, u_eq, atol=1e-9)


# -------------------------------------------------------------------- failure paths


def test_hard_clearance_infeasible_returns_failure() -> None:
    cfg = MpcConfig(clearance="hard", min_clearance_m=0.5, w_max_mps=0.01)
    mpc = PipeMpc(cfg)
    x0 = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0])  # 0.5 m below the limit
    res = mpc.solve(x0, np.zeros(4), REF)
    assert res.success is False
    assert "infeasible" in res.status
    assert mpc.failures == 1
    # No plan yet: the proportional fallback, finite and inside the limits.
    assert np.all(np.isfinite(res.u_cmd))
    assert np.all(np.abs(res.u_cmd) <= np.asarray(cfg.input_max))
    np.testing.assert_allclose(res.u_cmd, mpc.fallback_command(x0, REF))
    assert res.u_cmd[2] < 0.0  # it still commands a climb


@pytest.mark.parametrize("solver", ["ipopt", "sqpmethod"])
def test_nlp_solvers_report_the_infeasible_problem_too(solver: str) -> None:
    cfg = MpcConfig(clearance="hard", min_clearance_m=0.5, w_max_mps=0.01, solver=solver,
                    max_iter=50)  # type: ignore[arg-type]  # fmt: skip
    res = PipeMpc(cfg).solve(np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0]), np.zeros(4), REF)
    assert res.success is False and res.status


def test_same_problem_soft_is_feasible() -> None:
    cfg = MpcConfig(clearance="soft", min_clearance_m=0.5, w_max_mps=0.01)
    mpc = PipeMpc(cfg)
    res = mpc.solve(np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0]), np.zeros(4), REF)
    assert res.success, res.status


def test_nan_state_returns_failure_and_keeps_flying_the_plan() -> None:
    mpc = PipeMpc()
    bad = X0_OFFSET.copy()
    bad[2] = np.nan
    first = mpc.solve(bad, np.zeros(4), REF)
    assert first.success is False and "non-finite x0" in first.status
    assert np.all(np.isfinite(first.u_cmd))

    good = mpc.solve(X0_OFFSET, np.zeros(4), REF)
    assert good.success
    again = mpc.solve(bad, good.u_cmd, REF)
    assert again.success is False
    np.testing.assert_array_equal(again.u_cmd, good.u_plan[1])  # the plan's next input
    assert mpc.failures == 2
    # and it recovers on the next valid state
    assert mpc.solve(X0_OFFSET, good.u_cmd, REF).success


def test_nan_reference_or_disturbance_returns_failure() -> None:
    mpc = PipeMpc()
    res = mpc.solve(X0_OFFSET, np.zeros(4), MpcReference(float("nan"), 0.3))
    assert not res.success and np.all(np.isfinite(res.u_cmd))
    res = mpc.solve(X0_OFFSET, np.zeros(4), REF, disturbance=np.r_[np.inf, np.zeros(6)])
    assert not res.success and np.all(np.isfinite(res.u_cmd))
    res = mpc.solve(X0_OFFSET, np.zeros(4), REF, tan_slope=float("nan"))
    assert not res.success and np.all(np.isfinite(res.u_cmd))


# --------------------------------------------------------------------- cross-checks


@pytest.mark.parametrize("solver", ["ipopt", "sqpmethod"])
def test_nlp_solvers_and_ours_agree(solver: str) -> None:
    x0 = np.array([0.2, 1.3, 0.1, 0.2, 0.0, 0.05, 0.0])
    dist = np.array([0.02, 0.0, 0.005, 0.01, 0.0, 0.0, 0.0])
    kw = {"tan_slope": 0.2, "min_height_m": 1.25, "forward_room_m": 0.8}
    ours = PipeMpc(MpcConfig(tol=1e-10, max_iter=30)).solve(x0, np.zeros(4), REF, dist, **kw)
    nlp = PipeMpc(MpcConfig(solver=solver, max_iter=200)).solve(  # type: ignore[arg-type]
        x0, np.zeros(4), REF, dist, **kw
    )
    assert ours.success and nlp.success, (ours.status, nlp.status)
    np.testing.assert_allclose(ours.u_plan, nlp.u_plan, atol=1e-4)
    np.testing.assert_allclose(ours.x_plan, nlp.x_plan, atol=1e-4)


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        MpcConfig(horizon_steps=0)
    with pytest.raises(ValueError):
        MpcConfig(solver="sqpmethod", max_wall_time_s=0.05)  # sqpmethod has no time limit
    MpcConfig(solver="ipopt", max_wall_time_s=0.05)
    MpcConfig(max_wall_time_s=0.05)
    with pytest.raises(ValueError):
        MpcConfig(input_moves=21)
    with pytest.raises(ValueError):
        MpcWeights(heading=-1.0)
    with pytest.raises(ValueError):
        PipeMpc(MpcConfig(dt_s=0.1), ReducedModel(dt_s=0.05))
    with pytest.raises(ValueError):
        PipeMpc(P_terminal=np.eye(3))
    with pytest.raises(ValueError, match="semi-definite"):
        PipeMpc(P_terminal=-np.eye(7))


def test_compile_hook_is_used_and_gives_the_same_plan() -> None:
    seen: list[str] = []

    def hook(fn):  # a stand-in compiler: returns the function it was given
        seen.append(fn.name())
        return fn

    x0 = X0_OFFSET
    a = PipeMpc(compile_function=hook).solve(x0, np.zeros(4), REF)
    b = PipeMpc().solve(x0, np.zeros(4), REF)
    assert seen == ["pipe_mpc_rollout"]
    np.testing.assert_array_equal(a.u_plan, b.u_plan)


@pytest.fixture(scope="module")
def robust_mpc() -> PipeMpc:
    # One instance across examples: the warm start then carries over between wild states,
    # which is part of what is being exercised.
    return PipeMpc(MpcConfig(max_iter=3))


_finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


@settings(max_examples=12, derandomize=True, deadline=None)
@given(
    x0=st.lists(_finite, min_size=7, max_size=7),
    u_prev=st.lists(_finite, min_size=4, max_size=4),
    standoff=st.floats(min_value=-5.0, max_value=5.0),
    speed=st.floats(min_value=-1.0, max_value=1.0),
    slope=st.floats(min_value=-3.0, max_value=3.0),
)
def test_solve_never_raises_and_command_is_always_safe(
    robust_mpc: PipeMpc,
    x0: list[float],
    u_prev: list[float],
    standoff: float,
    speed: float,
    slope: float,
) -> None:
    mpc = robust_mpc
    res = mpc.solve(np.array(x0), np.array(u_prev), MpcReference(standoff, speed),
                    tan_slope=slope)  # fmt: skip
    assert isinstance(res.status, str)
    assert res.u_cmd.shape == (4,) and res.u_plan.shape == (20, 4)
    assert res.x_plan.shape == (21, 7)
    assert np.all(np.isfinite(res.u_cmd))
    assert np.all(np.abs(res.u_cmd) <= np.asarray(mpc.config.input_max))


# -- guidance.standoff: the riser's standoff from the range sensors ------------------------


def test_ray_cylinder_range_by_hand() -> None:
    from guidance.standoff import cone_range_m, cone_rays, ray_cylinder_range_m

    # A horizontal cylinder (radius 0.125) with its axis 1.625 m below: straight down 1.5 m.
    assert ray_cylinder_range_m([0, 0, 0], [0, 0, 1], [0, 0, 1.625], [1, 0, 0], 0.125) == (
        pytest.approx(1.5, abs=1e-12)
    )
    # 2 deg off the vertical across it: |t e - c| = R with c = (0, 0, 1.625) and
    # e = (0, sin a, cos a) gives t^2 - 2 c cos(a) t + c^2 - R^2 = 0.
    c, r, al = 1.625, 0.125, math.radians(2.0)
    t = c * math.cos(al) - math.sqrt((c * math.cos(al)) ** 2 - c * c + r * r)
    got = ray_cylinder_range_m([0, 0, 0], [0, math.sin(al), math.cos(al)], [0, 0, c], [1, 0, 0], r)
    assert got == pytest.approx(t, abs=1e-12)
    # 45 deg: it passes c / sqrt2 = 1.15 m from the axis, beyond the radius.
    assert ray_cylinder_range_m([0, 0, 0], [0, 1, 1], [0, 0, c], [1, 0, 0], r) is None
    assert ray_cylinder_range_m([0, 0, 0], [1, 0, 0], [0, 0, c], [1, 0, 0], r) is None
    assert ray_cylinder_range_m([0, 0, 0], [0, 0, -1], [0, 0, c], [1, 0, 0], r) is None
    # A riser rising ahead at 30 deg: the beam's lower edge (3 deg down) returns first. In the
    # vertical plane, the top line z = c - r / cos30 - x tan30 meets the ray z = x tan3.
    a = [math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))]
    rays = cone_rays([1, 0, 0], math.radians(3.0))
    t30, t3 = math.tan(math.radians(30)), math.tan(math.radians(3))
    x = (c - r / math.cos(math.radians(30))) / (t30 + t3)
    assert cone_range_m([0, 0, 0], rays, [0, 0, c], a, r) == pytest.approx(
        x / math.cos(math.radians(3)), rel=1e-9
    )


def test_depth_shift_inverts_the_range() -> None:
    from guidance.standoff import cone_range_m, cone_rays, depth_shift_for_range_m

    rays = cone_rays([0, 0, 1], math.radians(3.0))
    # Straight below, a range 0.1 m longer: the axis is 0.1 m deeper.
    shift = depth_shift_for_range_m(1.6, [0, 0, 0], rays, [0, 0, 1.625], [1, 0, 0], 0.125,
                                    shift_min_m=-1.45, shift_max_m=30.0, tol_m=1e-6)  # fmt: skip
    assert shift == pytest.approx(0.1, abs=1e-5)
    a = np.array([math.cos(0.5), 0.0, -math.sin(0.5)])
    fwd = cone_rays([1, 0, 0], math.radians(3.0))
    true_shift = -0.2
    r = cone_range_m([0, 0, 0], fwd, [0, 0, 1.625 + true_shift], a, 0.125)
    got = depth_shift_for_range_m(r, [0, 0, 0], fwd, [0, 0, 1.625], a, 0.125,
                                  shift_min_m=-1.45, shift_max_m=30.0, tol_m=1e-6)  # fmt: skip
    assert got == pytest.approx(true_shift, abs=1e-5)
    # Nearer than the cylinder can be within the bounds: something else.
    assert depth_shift_for_range_m(0.05, [0, 0, 0], rays, [0, 0, 1.625], [1, 0, 0], 0.125,
                                   shift_min_m=-1.45, shift_max_m=30.0) is None  # fmt: skip


def test_riser_profile_follows_a_bend_and_gates_out_module_tops() -> None:
    """Synthetic riser top z(s) = z0 + s^2 / (2 * 30 m) (a sag bend of radius 30 m) under a
    vehicle making 0.03 m per tick; echoes every tick, 40 % from module tops 0.325 m nearer,
    with seeded 1 cm noise. The filter must stay within 8 cm of the bend (it lags the
    steepening grade by a few cm) and reject the modules."""
    from guidance.standoff import RiserProfile

    rng = np.random.default_rng(5)
    prof = RiserProfile()
    z0, radius = 30.0, 30.0
    prof.update_grade(0.0, 0.03)
    prof.update_depth(z0, 0.05)
    errors, modules = [], 0
    for k in range(1, 400):
        s = 0.03 * k
        prof.predict(0.03, 0.1)
        truth = z0 + s * s / (2 * radius)
        module = (s % 3.0) < 1.2
        modules += module
        measured = truth - (0.325 if module else 0.0) + 0.01 * rng.standard_normal()
        prof.update_depth(measured, 0.03)
        errors.append(prof.depth_m - truth)
    assert max(abs(e) for e in errors[50:]) < 0.08
    assert float(np.sqrt(np.mean(np.square(errors[50:])))) < 0.05
    assert prof.grade == pytest.approx(12.0 / radius, abs=0.05)  # dz/ds = s / R at s = 12 m
    assert prof.rejected >= 0.9 * modules
