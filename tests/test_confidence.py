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


@pytest.mark.parametrize("W", [6, 7])
def test_galerkin_coarse_operator_is_pt_a_p(W):
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(9, W)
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


def test_strip_relaxation_solves_its_two_columns_exactly():
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, b = _random_stencil(12, 7, seed=3)
    x = np.random.default_rng(1).normal(size=b.shape)
    f = mg.strip_factor(C, S, E, SE, NE)
    y0, y1 = np.empty(C.shape[1]), np.empty(C.shape[1])
    mg._relax_strip(C, S, E, SE, NE, f, b, x, 2, y0, y1)
    Ax = np.empty_like(b)
    mg.apply_operator(C, S, E, SE, NE, x, Ax)
    assert np.abs((b - Ax)[2:4]).max() < 1e-12
    assert np.abs((b - Ax)[0]).max() > 1e-3  # untouched columns keep their residual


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
def test_fast_default_meets_the_accuracy_goal_on_a_twin_frame():
    # The default stopping residual was chosen on the error against the exact map (the
    # residual understates the speckle's near-null modes): hold it on a real twin frame.
    import warnings

    import mujoco
    from russ_sim.bench.contact import approach, phantom_pose, probe_down_quat, skin_point
    from russ_sim.control import ControlLoop
    from russ_sim.phantom import ArmPhantom
    from russ_sim.scene import build_model, reset_to_home
    from russ_sim.sensors import UltrasoundProbe

    model = build_model()
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    R, p = phantom_pose(model, data)
    ph = ArmPhantom()
    centre = ph.artery_centerline(np.array([-0.12]))[0]
    approach(ControlLoop(model, data), skin_point(ph, R, p, -0.12, centre[1]), probe_down_quat(R), 5.0)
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
    mg.residual(C, S, E, SE, NE, b, x, res)
    full = np.empty(((W + 1) // 2, C.shape[1]))
    mg._restrict(res, pw, pe, full)
    cheap = np.empty_like(full)
    mg._restrict_after_sweep(E, SE, NE, x, pw, pe, cheap)
    assert np.allclose(cheap, full, rtol=0, atol=1e-12 * np.abs(full).max())


@pytest.mark.parametrize("W, add", [(10, True), (11, True), (10, False), (11, False)])
def test_backward_sweep_with_just_in_time_prolongation(W, add):
    # relax_strips_corrected must equal the plain sequence: x (+)= P xc, backward sweep.
    from russ_sim.sensors import _confidence_mg as mg

    C, S, E, SE, NE, _ = _random_stencil(15, W, seed=11)
    rng = np.random.default_rng(6)
    b = rng.normal(size=C.shape)
    h = mg.Hierarchy(C, S, E, SE, NE)
    L = h.ws.lists
    cp, inv, f, pw, pe = L["cp"][0], L["inv"][0], L["f"][0], L["pw"][0], L["pe"][0]
    xc = rng.normal(size=((W + 1) // 2, C.shape[1]))
    x0 = rng.normal(size=C.shape) if add else np.zeros(C.shape)
    y0, y1 = np.empty(C.shape[1]), np.empty(C.shape[1])
    ref = x0.copy()
    mg._prolong_add(xc, pw, pe, ref)
    mg.relax_strips(C, S, E, SE, NE, cp, inv, f, b, ref, True, y0, y1)
    x = x0.copy() if add else np.full(C.shape, np.nan)  # without add, x need not be set
    mg.relax_strips_corrected(C, S, E, SE, NE, cp, inv, f, b, x, xc, pw, pe, add, y0, y1)
    assert np.allclose(x, ref, rtol=1e-12, atol=1e-12)
