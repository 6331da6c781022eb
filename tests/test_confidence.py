"""Karamalis confidence maps: the reference formulation, fast vs exact, physics of the
map (decay with depth, low under shadow) and the Eq. 4 correction angle."""

import numpy as np
import pytest
from russ_sim.sensors.confidence import confidence_map, correction_angle, edge_weights
from speckle_frames import speckle_image


def test_gamma_penalises_non_vertical_edges_only():
    w = edge_weights(np.full((20, 10), 100.0))  # flat image: s = 0 before the penalty
    assert np.allclose(w.vertical, 1.0 + 1e-5)
    for non_vertical in (w.horizontal, w.diag_down_right, w.diag_down_left):
        assert np.all(non_vertical < 1e-4)


def test_seeds_and_range():
    c = confidence_map(speckle_image((60, 40)), method="exact")
    assert c.dtype == np.float32 and c.shape == (60, 40)
    assert np.all(c[0] == 1.0) and np.all(c[-1] == 0.0)
    assert c.min() >= 0.0 and c.max() <= 1.0


@pytest.mark.slow
def test_fast_agrees_with_exact_full_size():
    img = speckle_image(shadow_cols=60, lumen=((250, 190), 40))
    exact = confidence_map(img, method="exact")
    fast = confidence_map(img, method="fast")
    diff = np.abs(fast - exact)
    assert diff.mean() < 0.01 and diff.max() < 0.05, (diff.mean(), diff.max())
    # Warm start from the previous frame's map (the loop's case) converges to the same map.
    nxt = speckle_image(seed=1, shadow_cols=60, lumen=((252, 190), 40))
    warm = confidence_map(nxt, method="fast", initial=exact)
    diff = np.abs(warm - confidence_map(nxt, method="exact"))
    assert diff.mean() < 0.01 and diff.max() < 0.05


def test_confidence_decreases_with_depth_and_is_low_under_shadow():
    img = speckle_image((275, 188), shadow_cols=40)
    c = confidence_map(img, method="exact")
    profile = c[:, 100:180].mean(axis=1)  # homogeneous tissue
    assert np.all(np.diff(profile[::10]) < 0)
    assert c[100:200, 5:30].mean() < 0.5 * c[100:200, 120:180].mean()


@pytest.mark.parametrize("side, sign", [("left", 1.0), ("right", -1.0)])
def test_correction_angle_points_to_the_coupled_side(side, sign):
    img = speckle_image((275, 188), shadow_cols=60, shadow_side=side)
    ang = correction_angle(confidence_map(img, method="exact"))
    assert ang.valid
    assert np.sign(ang.theta) == sign
    assert 2.0 < np.degrees(abs(ang.theta)) < 45.0


def test_correction_angle_zero_when_symmetric():
    c = np.tile(np.linspace(1.0, 0.0, 100)[:, None], (1, 61))
    ang = correction_angle(c)
    assert abs(ang.theta) < 1e-12 and ang.valid


@pytest.mark.parametrize("bad", [np.zeros((2, 5)), np.zeros(10), np.full((10, 10), np.nan)])
def test_bad_images_are_refused(bad):
    with pytest.raises(ValueError):
        confidence_map(bad)


def test_unknown_method_names_the_choices():
    with pytest.raises(ValueError, match="fast"):
        confidence_map(np.zeros((10, 10)), method="amg")


# --- the multigrid behind method="fast" -------------------------------------------------

def _random_stencil(H, W, seed=0):
    from russ_sim.sensors import _confidence_mg as mg

    rng = np.random.default_rng(seed)
    shapes = [(H - 1, W), (H, W - 1), (H - 1, W - 1), (H - 1, W - 1)]
    weights = [np.exp(-rng.uniform(0.0, 12.0, s)) + 1e-5 for s in shapes]  # 10⁻⁵ … 1, like the map
    return mg.fine_stencil(*weights)


def _dense(C, S, E, SE, NE):
    from russ_sim.sensors import _confidence_mg as mg

    m, n = C.shape
    A = np.zeros((m * n, m * n))
    for c in range(m):
        for r in range(n):
            for dc in (-1, 0, 1):
                for dr in (-1, 0, 1):
                    if 0 <= c + dc < m and 0 <= r + dr < n:
                        A[c * n + r, (c + dc) * n + r + dr] = mg._entry(C, S, E, SE, NE, c, r, dc, dr)
    return A


@pytest.mark.parametrize("H, W", [(9, 6), (9, 7), (9, 1), (9, 2), (9, 3), (3, 5), (4, 4)])
def test_galerkin_coarse_operator_is_pt_a_p(H, W):
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(H, W)
    A = _dense(C, S, E, SE, NE)
    assert np.allclose(A, A.T)
    pw, pe = mg.interpolation_weights(C, S, E, SE, NE)
    m, n = C.shape
    mc = (m + 1) // 2
    P = np.zeros((m * n, mc * n))
    for c in range(m):
        for r in range(n):
            if c % 2 == 0:
                P[c * n + r, (c // 2) * n + r] = 1.0
            else:
                P[c * n + r, (c // 2) * n + r] = pw[c, r]
                if c + 1 < m:
                    P[c * n + r, (c // 2 + 1) * n + r] = pe[c, r]
    coarse = _dense(*mg.galerkin(C, S, E, SE, NE, pw, pe))
    assert np.allclose(coarse, P.T @ A @ P, rtol=1e-12, atol=1e-14)
    # interpolation reproduces a constant away from the last column
    assert np.allclose((pw + pe)[1:m - 1:2], 1.0)


@pytest.mark.parametrize("H, W", [(3, 2), (3, 5), (4, 1), (6, 2), (12, 7)])  # 1 or n rows, 1 or m columns
def test_operator_apply_is_the_dense_matrix(H, W):
    # apply_operator (one loop per column, end rows apart) against the assembled matrix,
    # on float64 and on float32 stencils (the hierarchy's) with a float64 vector
    from russ_sim.sensors import _confidence_mg as mg

    stencil = _random_stencil(H, W, seed=H * W)[:5]
    x = np.random.default_rng(H + W).normal(size=stencil[0].shape)
    ref = (_dense(*stencil) @ x.ravel()).reshape(x.shape)
    for dtype, tol in ((np.float64, 1e-12), (np.float32, 1e-6)):
        st = tuple(a.astype(dtype) for a in stencil)
        out = np.empty_like(x)
        mg.apply_operator(*st, x, out)
        assert np.allclose(out, ref, rtol=tol, atol=tol * np.abs(ref).max()), dtype
        assert np.isclose(mg._apply(*st, x, out, True)[0], np.sum(x * ref), rtol=tol * 10)  # the CG steps' x·Ax


@pytest.mark.parametrize("H, W", [(3, 2), (3, 5), (4, 1), (6, 2), (12, 7)])
def test_fine_laplacian_apply_is_the_dense_matrix(H, W):
    # The outer iteration's operator: float32 weights in Laplacian form plus the seed
    # weights G (apply_fine), against the float64 matrix of the same edge weights.
    from russ_sim.sensors import _confidence_mg as mg
    from russ_sim.sensors.confidence import EdgeWeights

    rng = np.random.default_rng(H * W + 1)
    shapes = [(H - 1, W), (H, W - 1), (H - 1, W - 1), (H - 1, W - 1)]
    w = EdgeWeights(*(np.exp(-rng.uniform(0.0, 12.0, sh)) + 1e-5 for sh in shapes))
    ref_stencil = mg.fine_stencil(*w)
    x = rng.normal(size=ref_stencil[0].shape)
    ref = (_dense(*ref_stencil[:5]) @ x.ravel()).reshape(x.shape)
    C, S, E, SE, NE = (np.empty(x.shape, np.float32) for _ in range(5))
    b, G = np.empty(x.shape), np.empty((x.shape[0], 2))
    mg.weights_stencil(w, C, S, E, SE, NE, b, G)
    assert np.array_equal(b, ref_stencil[5])
    out = np.empty_like(x)
    dot = mg.apply_fine(S, E, SE, NE, G, x, out)
    assert np.allclose(out, ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())
    assert np.isclose(dot, np.sum(x * ref), rtol=1e-5)
    # a constant field feels only the seeds: A·1 = G on the first and last rows, 0 between
    ones = np.ones_like(x)
    mg.apply_fine(S, E, SE, NE, G, ones, out)
    seeds = np.zeros_like(x)
    seeds[:, 0] += G[:, 0]
    seeds[:, -1] += G[:, 1]
    assert np.allclose(out, seeds, rtol=1e-12, atol=1e-300)
    # G's bottom column: the last unseeded row's links to the bottom seeds, from the weights
    bottom = w.vertical[H - 2].copy()
    bottom[:-1] += w.diag_down_right[H - 2]  # (H−2, c)–(H−1, c+1)
    bottom[1:] += w.diag_down_left[H - 2]  # (H−2, c+1)–(H−1, c)
    assert np.allclose(G[:, 1], bottom, rtol=1e-12)


@pytest.mark.parametrize("H", [12, 3, 4, 5])  # n = H − 2 rows: 10, and the short chains 1, 2, 3
@pytest.mark.parametrize("c", [0, 2, 4])  # strips 0 and 2 are factored top-down (LU), strip 1 bottom-up (UL)
def test_strip_relaxation_solves_its_two_columns_exactly(c, H):
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, b = _random_stencil(H, 7, seed=3)
    x = np.random.default_rng(1).normal(size=b.shape)
    f = mg.strip_factor(C, S, E, SE, NE)
    y0, y1 = np.empty(C.shape[1]), np.empty(C.shape[1])
    mg._relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1)
    Ax = np.empty_like(b)
    mg.apply_operator(C, S, E, SE, NE, x, Ax)
    assert np.abs((b - Ax)[c:c + 2]).max() < 1e-12
    assert np.abs((b - Ax)[6]).max() > 1e-3  # untouched columns keep their residual


def test_v_cycle_is_a_symmetric_positive_preconditioner():
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(40, 25, seed=5)
    h = mg.Hierarchy(C, S, E, SE, NE)
    rng = np.random.default_rng(2)
    u, v = rng.normal(size=C.shape), rng.normal(size=C.shape)
    Mu, Mv = h.v_cycle(u), h.v_cycle(v)
    assert abs(np.sum(v * Mu) - np.sum(u * Mv)) < 1e-9 * np.sqrt(np.sum(u * Mu) * np.sum(v * Mv))
    assert np.sum(u * Mu) > 0 and np.sum(v * Mv) > 0


def test_multigrid_solves_a_homogeneous_anisotropic_image_in_a_few_iterations():
    from russ_sim.sensors.confidence import _solve_fast

    # A flat image: vertical weights 1, every non-vertical edge at the γ penalty (~1e-5),
    # the anisotropy that defeats point smoothers; the line-based cycle shrugs it off.
    w = edge_weights(np.full((550, 375), 80.0))
    x, iterations = _solve_fast(w, 550, 375, 1e-8, None)
    assert 0 < iterations <= 6
    # and the answer is the 1-D random walk between the seeds: linear in depth
    assert np.allclose(x[:, 100], np.linspace(1, 0, 550)[1:-1], atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("x_arm, dy, tilt, force", [
    (-0.12, 0.0, 0.0, 5.0),  # the benchmark's frame: pressed above the artery
    (-0.161, 0.008, -0.144, 1.44),  # tilted, lightly pressed: 56 % of the scanlines coupled
    (-0.163, 0.010, 0.0, 7.82),  # a shadow edge along a diagonal (the old scheme's worst)
])
def test_fast_default_meets_the_accuracy_goal_on_twin_frames(x_arm, dy, tilt, force):
    # The default stopping residual was chosen on the error against the exact map (the
    # residual understates the speckle's near-null modes): hold it on real twin frames.
    import warnings

    import mujoco
    from russ_sim.control.scenarios import approach
    from russ_sim.phantom.pose import phantom_pose, skin_point
    from russ_sim.planning.orientation import probe_down_quat
    from russ_sim.control import ControlLoop
    from russ_sim.phantom import ArmPhantom
    from russ_sim.scene import build_model, reset_to_home
    from russ_sim.sensors import UltrasoundProbe

    model = build_model()
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    R, p = phantom_pose(model, data)
    ph = ArmPhantom()
    centre = ph.artery_centerline(np.array([x_arm]))[0]
    quat = probe_down_quat(R)
    if tilt:  # about the probe's own x axis (along the arm): one side of the face lifts
        Rp = np.empty(9)
        mujoco.mju_quat2Mat(Rp, quat)
        c, s = np.cos(tilt), np.sin(tilt)
        mujoco.mju_mat2Quat(quat, (Rp.reshape(3, 3) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])).ravel())
    approach(ControlLoop(model, data), skin_point(ph, R, p, x_arm, centre[1] + dy), quat, force)
    image = UltrasoundProbe(model).render(data).image
    assert image.shape == (550, 375)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback to the exact solve
        fast = confidence_map(image)
    diff = np.abs(fast - confidence_map(image, method="exact"))
    assert diff.mean() < 0.01 and diff.max() < 0.05, (diff.mean(), diff.max())


def test_fused_image_stencil_matches_edge_weights_then_fine_stencil():
    from russ_sim.sensors import _confidence_mg as mg
    from russ_sim.sensors.confidence import EPSILON

    for img in (speckle_image((60, 41), shadow_cols=10), np.full((7, 5), 3.0),
                np.random.default_rng(4).uniform(size=(3, 2))):
        ref = mg.fine_stencil(*edge_weights(img))
        H, W = img.shape
        out = [np.full((W, H - 2), np.nan) for _ in range(6)]
        mg.image_stencil(np.asarray(img, dtype=np.float64), 2.0, 90.0, 0.05, EPSILON, *out, np.empty((5, W, H)))
        for a, b in zip(out, ref):
            assert np.allclose(a, b, rtol=1e-12, atol=1e-300)


def test_reused_workspace_gives_the_same_maps():
    # The fast path keeps its arrays between calls (per shape and thread): alternating two
    # frames must give each frame's own map, the same as in a fresh process.
    from russ_sim.sensors import confidence as cf

    a, b = speckle_image((80, 50), seed=2, shadow_cols=12), speckle_image((80, 50), seed=3)
    cf._workspaces.by_shape = {}
    first_a = confidence_map(a)
    first_b = confidence_map(b)
    assert np.array_equal(confidence_map(a), first_a) and np.array_equal(confidence_map(b), first_b)
    assert not np.array_equal(first_a, first_b)
    for img, fast in ((a, first_a), (b, first_b)):
        assert np.abs(fast - confidence_map(img, method="exact")).max() < 0.05


def test_k_cycle_step_is_the_energy_optimal_combination():
    # The two inner CG steps of the K-cycle: x = t1·c + t2·d minimising the A-norm error
    # over span{c, d}, i.e. the residual b − A x is orthogonal to c and to d.
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(30, 12, seed=7)
    rng = np.random.default_rng(3)
    b, c, d = (rng.normal(size=C.shape) for _ in range(3))
    v, w, rt, x = (np.empty_like(b) for _ in range(4))
    rho1, a1 = mg._k_combine(C, S, E, SE, NE, b, c, v, rt)
    mg._k_finish(C, S, E, SE, NE, c, v, d, w, rt, rho1, a1, x)
    Ax = np.empty_like(b)
    mg.apply_operator(C, S, E, SE, NE, x, Ax)
    res = b - Ax
    scale = np.linalg.norm(b)
    assert abs(np.sum(res * c)) < 1e-10 * scale * np.linalg.norm(c)
    assert abs(np.sum(res * d)) < 1e-10 * scale * np.linalg.norm(d)


@pytest.mark.parametrize("W", [40, 41, 38])
def test_k_steps_from_the_sweep_bookkeeping_are_the_operator_ones(W):
    # The K-cycle's inner steps take A c and A d from the residual the last forward strip
    # sweep leaves (b − A c on odd columns only), not from the 9-point operator: on a
    # float64 hierarchy that must match the operator to rounding, and the step must stay
    # the energy-optimal combination (residual orthogonal to c and d).
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(30, W, seed=W)
    h = mg.Hierarchy(C, S, E, SE, NE, workspace=mg.Workspace(*C.shape, np.float64))
    L, ws = h.ws.lists, h.ws
    k = 1
    assert len(h.levels) >= k + 3
    lists = [L[q] for q in ("C", "S", "E", "SE", "NE", "cp", "inv", "f", "pw", "pe", "b", "x")]
    Ck, Sk, Ek, SEk, NEk = h.levels[k]
    b = np.random.default_rng(W).normal(size=Ck.shape)
    c, d, rho_c, rho_d, rt, x, Ac, Ad = (np.zeros_like(b) for _ in range(8))
    mg._v_cycle(*lists, k, b, c, ws.y0, ws.y1, False)
    mg.apply_operator(Ck, Sk, Ek, SEk, NEk, c, Ac)
    rho1, a1 = mg._k_combine_swept(Ek, SEk, NEk, b, c, L["x"][k + 1], rho_c, rt)
    scale = np.linalg.norm(b) * np.linalg.norm(c)
    assert abs(rho1 - np.sum(c * Ac)) < 1e-10 * scale and abs(a1 - np.sum(c * b)) < 1e-10 * scale
    odd = np.arange(1, Ck.shape[0] - 1, 2)
    assert np.abs((b - Ac)[odd] - rho_c[odd]).max() < 1e-10 * np.abs(b).max()
    assert np.abs(rt - (b - a1 / rho1 * Ac)).max() < 1e-9 * np.abs(b).max()
    mg._v_cycle(*lists, k, rt, d, ws.y0, ws.y1, False)
    mg._k_finish_swept(Ek, SEk, NEk, b, c, d, L["x"][k + 1], rho_c, rho_d, rt, rho1, a1, x)
    mg.apply_operator(Ck, Sk, Ek, SEk, NEk, x, Ad)
    res = b - Ad
    assert abs(np.sum(res * c)) < 1e-9 * np.linalg.norm(b) * np.linalg.norm(c)
    assert abs(np.sum(res * d)) < 1e-9 * np.linalg.norm(b) * np.linalg.norm(d)
    assert np.linalg.norm(res) < np.linalg.norm(b)


@pytest.mark.parametrize("W, pre", [(40, False), (40, True), (33, False)])
def test_compiled_k_cycle_is_the_recursive_one_bit_for_bit(W, pre):
    # k12_cycle (the fast path's K-cycle on levels 1 and 2 in one compiled call) against
    # the Python recursion over the levels it replaces, on a float32 hierarchy as in use.
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(50, W, seed=11)
    h = mg.Hierarchy(C, S, E, SE, NE, workspace=mg.Workspace(*C.shape, np.float32))
    assert len(h.levels) >= 4
    b = np.random.default_rng(4).normal(size=C.shape)
    compiled, recursive = np.empty_like(b), np.empty_like(b)
    h.k_cycle_into(b, compiled, (1, 2), pre)
    h._cycle(0, b, recursive, (1, 2), pre)
    assert np.array_equal(compiled, recursive)
    assert np.abs(compiled).max() > 0


def test_k_cycle_preconditioned_cg_reaches_the_exact_solution():
    from russ_sim.sensors.confidence import _solve_exact, _solve_fast

    img = speckle_image((120, 90), seed=5, shadow_cols=20, lumen=((60, 45), 12))
    w = edge_weights(img)
    exact = _solve_exact(w, 120, 90)
    x, iterations = _solve_fast(w, 120, 90, 1e-10, None)  # V(1,1) cycles below 1e-6
    assert iterations > 0
    assert np.abs(x - exact).max() < 1e-6
    x, iterations = _solve_fast(w, 120, 90, 1e-6, None)  # V(0,1) cycles, as the default
    assert 0 < iterations < 40
    assert np.abs(x - exact).max() < 1e-3


@pytest.mark.parametrize("H, W", [(9, 2), (9, 3), (9, 4), (3, 6), (4, 9), (12, 17)])  # images are ≥ 3×2
def test_compiled_cg_solves_small_grids_exactly(H, W):
    # Hierarchy.solve (fcg) on grids of 2–6 levels (fewer than four: V-cycles instead of
    # the K12 cycle) and 1–10 rows, against SuperLU, from a cold and a warm start.
    from russ_sim.sensors.confidence import _solve_exact, _solve_fast

    img = np.random.default_rng(H * W).uniform(0, 255, (H, W))
    w = edge_weights(img)
    exact = _solve_exact(w, H, W)
    for tol in (1e-10, 1e-6):  # float64 V(1,1) cycles, float32 V(0,1) cycles with clusters
        x, iterations = _solve_fast(w, H, W, tol, None)
        assert iterations > 0 or np.abs(exact).max() == 0
        assert np.abs(x - exact).max() < (1e-7 if tol < 1e-6 else 1e-3)
    x, iterations = _solve_fast(w, H, W, 1e-10, np.clip(exact + 0.01, 0, 1))
    assert iterations >= 0 and np.abs(x - exact).max() < 1e-7


def test_compiled_cg_reports_no_convergence_and_the_map_falls_back_to_exact(monkeypatch):
    from russ_sim.sensors import _confidence_mg as mg
    from russ_sim.sensors import confidence as cf

    img = speckle_image((60, 40), seed=2, shadow_cols=8, lumen=((30, 20), 6))
    exact = confidence_map(img, method="exact")
    monkeypatch.setattr(cf, "MAX_ITERATIONS", 1)  # one iteration cannot reach tol 1e-5 here
    with pytest.warns(RuntimeWarning, match="exact solve"):
        fallback = confidence_map(img)
    assert np.array_equal(fallback, exact)
    # Hierarchy.solve itself: −1 after max_iterations, and clear errors for bad arguments
    ws = cf._workspace(40, 58)
    C, S, E, SE, NE, b = ws.fine()
    mg.weights_stencil(edge_weights(img), C, S, E, SE, NE, b, ws.ground)
    h = mg.Hierarchy(C, S, E, SE, NE, workspace=ws)
    r, z, p, Ap, x = ws.outer(np.float32)
    assert h.solve(b, r, z, p, Ap, x, 1e-5, max_iterations=1) == -1
    with pytest.raises(ValueError, match="max_iterations"):
        h.solve(b, r, z, p, Ap, x, 1e-5, max_iterations=0)
    with pytest.raises(ValueError, match="fine shape"):
        h.solve(b, r, z, p, Ap, x.T.copy(), 1e-5)
    with pytest.raises(ValueError, match="tol"):
        h.solve(b, r, z, p, Ap, x, float("nan"))


@pytest.mark.parametrize("W", [10, 11])
def test_restriction_after_a_sweep_equals_the_restricted_residual(W):
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(15, W, seed=9)
    b = np.random.default_rng(5).normal(size=C.shape)
    h = mg.Hierarchy(C, S, E, SE, NE)
    cp, inv, f = h.ws.lists["cp"][0], h.ws.lists["inv"][0], h.ws.lists["f"][0]
    pw, pe = h.ws.lists["pw"][0], h.ws.lists["pe"][0]
    x = np.zeros_like(b)
    y0, y1 = np.empty(C.shape[1]), np.empty(C.shape[1])
    mg.relax_strips(C, S, E, SE, NE, cp, inv, f, b, x, False, y0, y1)
    res = np.empty_like(b)
    mg.apply_operator(C, S, E, SE, NE, x, res)
    res = b - res
    full = np.empty(((W + 1) // 2, C.shape[1]))
    mg._restrict(res, pw, pe, full)
    cheap = np.empty_like(full)
    mg._restrict_after_sweep(E, SE, NE, x, pw, pe, cheap)
    assert np.allclose(cheap, full, rtol=0, atol=1e-12 * np.abs(full).max())


@pytest.mark.parametrize("kind, seed", [("backward", 11), ("wave", 13)])
@pytest.mark.parametrize("H, W, add", [(15, 10, True), (15, 11, True), (15, 10, False), (15, 11, False),
                                       (15, 1, False), (15, 2, True), (15, 3, False), (15, 5, True),
                                       (3, 10, True), (4, 11, False), (5, 10, False)])  # n = H − 2 rows: 1, 2, 3
def test_sweep_with_just_in_time_prolongation(H, W, add, kind, seed):
    # relax_strips_corrected (backward) and relax_strips_wave (forward, substitutions
    # overlapped with eliminations) must equal the plain sequence: x (+)= P xc, then the
    # sweep in that direction.
    from russ_sim.sensors import _confidence_mg as mg

    backward = kind == "backward"
    C, S, E, SE, NE, _ = _random_stencil(H, W, seed=seed)
    rng = np.random.default_rng(seed - 5)
    b = rng.normal(size=C.shape)
    h = mg.Hierarchy(C, S, E, SE, NE)
    L = h.ws.lists
    cp, inv, f, pw, pe = L["cp"][0], L["inv"][0], L["f"][0], L["pw"][0], L["pe"][0]
    xc = rng.normal(size=((W + 1) // 2, C.shape[1]))
    x0 = rng.normal(size=C.shape) if add else np.zeros(C.shape)
    y0, y1 = np.empty(2 * C.shape[1]), np.empty(2 * C.shape[1])  # the wave sweep holds two strips
    ref = x0.copy()
    mg._prolong_add(xc, pw, pe, ref)
    mg.relax_strips(C, S, E, SE, NE, cp, inv, f, b, ref, backward, y0, y1)
    x = x0.copy() if add else np.full(C.shape, np.nan)  # without add, x need not be set
    if backward:
        mg.relax_strips_corrected(C, S, E, SE, NE, cp, inv, f, b, x, xc, pw, pe, add, y0, y1)
    else:
        mg.relax_strips_wave(C, S, E, SE, NE, cp, inv, f, b, x, xc, add, y0, y1)
    assert np.allclose(x, ref, rtol=1e-12, atol=1e-12)
    if kind == "wave":
        with pytest.raises(ValueError, match="2n"):
            mg.relax_strips_wave(C, S, E, SE, NE, cp, inv, f, b, x, xc, add, y0[:C.shape[1]], y1)


def _cluster_stencil(H=40, W=31, seed=0):
    # Sparse strong edges (below percolation) among ε ones: many clusters at both levels.
    from russ_sim.sensors import _confidence_mg as mg

    rng = np.random.default_rng(seed)
    weights = []
    for shape in [(H - 1, W), (H, W - 1), (H - 1, W - 1), (H - 1, W - 1)]:
        u = rng.uniform(size=shape)
        strong = np.exp(-rng.uniform(0.0, 6.0, shape))  # ≥ 2.5e-3: level 0
        middle = rng.uniform(5e-4, 2e-3, shape)  # level 1 only
        weights.append(np.where(u < 0.12, strong, np.where(u < 0.22, middle, 0.0)) + 1e-5)
    return mg.fine_stencil(*weights)


def _setup_clusters(h, max_size):
    return h.setup_clusters(max_size)


def _sparse(C, S, E, SE, NE):
    import scipy.sparse as sp

    return sp.csr_matrix(_dense(C, S, E, SE, NE))


@pytest.mark.parametrize("max_size", [2000, 6])
def test_clusters_are_the_connected_sets_of_strong_edges(max_size):
    from scipy.sparse.csgraph import connected_components

    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _cluster_stencil()
    h = mg.Hierarchy(C, S, E, SE, NE)
    ws = h.ws
    n0, n1 = _setup_clusters(h, max_size)
    A = _sparse(C, S, E, SE, NE)
    N = A.shape[0]
    assert n0 > 20 and n1 > 20
    labs, spaces = [], []
    for q, (t, count) in enumerate(zip(mg.CLUSTER_THRESHOLDS, (n0, n1))):
        G = A.copy()
        G.setdiag(0)
        G.data = np.where(-G.data >= t, 1.0, 0.0)
        G.eliminate_zeros()
        _, comp = connected_components(G, directed=False)
        sizes = np.bincount(comp)
        kept = (sizes[comp] >= 2) & (sizes[comp] <= max_size)
        lab = (ws.lab0, ws.lab1)[q][:N]
        assert np.array_equal(lab >= 0, kept)
        # the same partition: one label per kept component, labels 0 … count−1
        pairs = np.unique(np.stack([comp[kept], lab[kept]]), axis=1)
        assert pairs.shape[1] == len(np.unique(comp[kept])) == count
        assert np.array_equal(np.unique(lab[kept]), np.arange(count))
        Z = np.zeros((N, count))
        Z[np.nonzero(kept)[0], lab[kept]] = 1.0
        d = np.einsum("ik,ik->k", Z, A @ Z)  # 1_kᵀ A 1_k
        assert np.allclose((ws.invd0, ws.invd1)[q][:count] * d, 1.0, rtol=1e-10)
        labs.append(lab)
        spaces.append(Z)
    # nested: a level-0 cluster lies in one level-1 cluster K (parent0) or in none kept
    # (−1: its level-1 set is too large), and g0 = 1_Kᵀ A 1_k
    coupling = spaces[1].T @ (A @ spaces[0])
    for k in range(n0):
        members = labs[1][labs[0] == k]
        assert np.all(members == members[0]) and ws.parent0[k] == members[0]
        if members[0] >= 0:
            assert np.isclose(ws.g0[k], coupling[members[0], k], rtol=1e-9, atol=1e-15)
    if max_size == 6:
        assert np.any(ws.parent0[:n0] < 0)


@pytest.mark.parametrize("max_size", [2000, 6])
def test_cluster_correction_shifts_each_cluster_by_its_optimal_constant(max_size):
    # cluster_correct takes the residual from the sweep's bookkeeping, not from the
    # operator: compare with the explicit recipe — level 0: δ_k = 1_kᵀ ρ / 1_kᵀ A 1_k,
    # ρ = r − A z; level 1: the same, less what the level-0 shifts inside each level-1
    # cluster K do to its residual (1_Kᵀ A 1_k δ_k) — and the products returned.
    from russ_sim.sensors import _confidence_mg as mg

    for W in (31, 30):  # the last column alone, or in a strip
        C, S, E, SE, NE, _ = _cluster_stencil(W=W, seed=W)
        h = mg.Hierarchy(C, S, E, SE, NE)
        n0, n1 = _setup_clusters(h, max_size)
        ws = h.ws
        A = _sparse(C, S, E, SE, NE)
        m, n = C.shape
        N = m * n
        rng = np.random.default_rng(8)
        r, u = rng.normal(size=C.shape), rng.normal(size=C.shape)
        z = np.empty_like(r)
        h.k_cycle_into(r, z)
        rho = r.ravel() - A @ z.ravel()
        lab0, lab1, parent0 = ws.lab0[:N], ws.lab1[:N], ws.parent0[:n0]
        d0 = np.bincount(lab0[lab0 >= 0], rho[lab0 >= 0], n0) * ws.invd0[:n0]
        inside = parent0 >= 0
        rho1 = np.bincount(lab1[lab1 >= 0], rho[lab1 >= 0], n1)
        rho1 -= np.bincount(parent0[inside], (ws.g0[:n0] * d0)[inside], n1)
        d1 = rho1 * ws.invd1[:n1]
        ref = z.ravel().copy()
        ref[lab0 >= 0] += d0[lab0[lab0 >= 0]]
        ref[lab1 >= 0] += d1[lab1[lab1 >= 0]]
        ref = ref.reshape(m, n)
        assert np.abs(ref - z).max() > 1e-3 * np.abs(z).max()  # a real correction
        zu, zr = h.correct_clusters(z, u, r)
        assert np.abs(z - ref).max() < 1e-9 * np.abs(ref).max()
        assert np.isclose(zu, np.sum(ref * u)) and np.isclose(zr, np.sum(ref * r))


def test_image_dtype_does_not_change_the_map():
    # The compiled stencil reads uint8, float32 and float64 images as they are; any other
    # dtype is converted. The same values give the same map bit for bit.
    img = np.clip(speckle_image((90, 60), seed=8, shadow_cols=15), 0, 255).round()
    ref = confidence_map(img.astype(np.float64))
    for dtype in (np.uint8, np.float32, np.int16, np.uint16):
        assert np.array_equal(confidence_map(img.astype(dtype)), ref), dtype
    assert np.array_equal(confidence_map(np.asfortranarray(img)), ref)
