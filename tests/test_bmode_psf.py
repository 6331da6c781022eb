"""The B-mode's imaging system against its physics reference (SIMUS, table in
russ_sim/sensors/data): the fitted kernels, the twin's speckle size and its growth with
depth, the tissue level over depth under the TGC preset, the lumen's haze, and the table
being what scripts/simus_reference.py computes."""

import mujoco
import numpy as np
import pytest

from russ_sim.control import ControlLoop, Target
from russ_sim.control.scenarios import approach
from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.sensors.psf import (
    LATERAL_HALF,
    discrete_speckle_fwhm,
    edge_fall_off_db,
    edge_fall_off_exponent,
    edge_fall_off_geometry_db,
    load_reference,
    pedestal_taps,
    row_kernels,
)
from russ_sim.sensors._bmode_kernel import aperture_power
from russ_sim.sensors.speckle import envelope_from_bmode, speckle_size, uniform_columns
from russ_sim.sensors.ultrasound import UltrasoundConfig, UltrasoundProbe

PH = ArmPhantom()
REF = load_reference()
PX = 1e-4  # m per pixel, both axes
MUSCLE, BONE = 3, 4


def _reference_at(depth: float, key: str) -> float:
    pts = REF["point_targets"]
    return float(np.interp(depth, [p["peak_depth_m"] for p in pts], [p[key] for p in pts]))


def _pressed_frame(x: float, force: float = 5.0, config: UltrasoundConfig = UltrasoundConfig()):
    from russ_sim.scene import build_model, reset_to_home

    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    R, p = phantom_pose(m, d)
    centre = PH.artery_centerline(np.array([x]))[0]
    point, q = skin_point(PH, R, p, x, centre[1]), probe_down_quat(R)
    loop = ControlLoop(m, d)
    approach(loop, point, q, force)
    loop.step(Target(point, q, force), n_control=100)
    return UltrasoundProbe(m, config).render(d)


@pytest.fixture(scope="module")
def upper_arm():
    return _pressed_frame(-0.12)


def _full_lateral(k, v: int, reach: int = 80) -> np.ndarray:
    full = pedestal_taps(float(k.pedestal_amp[v]), float(k.pedestal_decay[v]), reach)
    full[reach - LATERAL_HALF:reach + LATERAL_HALF + 1] += k.lateral[v]
    return full


def test_the_row_kernels_have_the_reference_psfs_speckle_and_side_lobe_energy():
    pts = REF["point_targets"]
    depths = tuple(float(p["peak_depth_m"]) for p in pts)
    k = row_kernels(depths, PX, (0.0, PX))
    for v, p in enumerate(pts):
        assert discrete_speckle_fwhm(k.axial[v]) * PX == pytest.approx(p["speckle_axial_fwhm_0.1mm_m"], rel=0.01)
        full = _full_lateral(k, v)
        assert discrete_speckle_fwhm(full) * PX == pytest.approx(p["speckle_lateral_fwhm_m"], rel=0.01)
        # the energy an anechoic disc of 1.5 mm keeps from its surroundings (lateral side lobes)
        r = np.abs(np.arange(len(full)) - (len(full) - 1) // 2)
        outside = np.sum(full[r > 15] ** 2) / np.sum(full**2)
        assert 10 * np.log10(outside) == pytest.approx(10 * np.log10(p["energy_outside_radius"]["1.5mm"]), abs=2.0)
        assert np.sum(k.axial[v].astype(float) ** 2) * np.sum(full**2) == pytest.approx(1.0, rel=1e-3)


def test_the_reference_psfs_speckle_agrees_with_its_simulated_speckle():
    # the table's PSF-derived speckle FWHM (noise-free) against speckle SIMUS itself formed
    # from random scatterers: one 3 × 5 mm band per depth, ~12 speckles across, so ~10-15 %
    # estimation noise per band
    ratios = []
    for band in REF["speckle"]:
        d = band["depth_m"]
        a = band["axial_fwhm_0.1mm_m"] / _reference_at(d, "speckle_axial_fwhm_0.1mm_m")
        lat = band["lateral_fwhm_m"] / _reference_at(d, "speckle_lateral_fwhm_m")
        assert 0.75 < a < 1.25 and 0.75 < lat < 1.25, (d, a, lat)
        ratios += [a, lat]
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.1)  # no bias beyond the bands' noise


def _muscle_speckle(frame, depth: float, height: float = 0.004, margin_px: int = 60):
    rows = slice(int(round((depth - height / 2) / PX)), int(round((depth + height / 2) / PX)))
    # no bone or lumen above (no shadow or enhancement), clear of the aperture's edge fall-off
    clear = (np.cumsum(frame.tissue == BONE, axis=0) == 0) & (np.cumsum(frame.vessel_mask, axis=0) == 0)
    inner = np.where(clear, frame.tissue, 0)
    inner[:, :margin_px] = inner[:, -margin_px:] = 0
    cols = uniform_columns(inner, MUSCLE, rows)
    assert cols.stop - cols.start >= 60, f"no muscle block at {depth * 1e3:.0f} mm"
    return speckle_size(envelope_from_bmode(frame.image[rows, cols], UltrasoundConfig().dynamic_range), (PX, PX))


def test_the_twins_speckle_size_and_its_growth_with_depth_match_simus(upper_arm):
    got = {d: _muscle_speckle(upper_arm, d) for d in (0.010, 0.025)}
    for d, s in got.items():
        assert s.axial == pytest.approx(_reference_at(d, "speckle_axial_fwhm_0.1mm_m"), rel=0.2), d
        assert s.lateral == pytest.approx(_reference_at(d, "speckle_lateral_fwhm_m"), rel=0.2), d
    for axis, key in (("axial", "speckle_axial_fwhm_0.1mm_m"), ("lateral", "speckle_lateral_fwhm_m")):
        twin = getattr(got[0.025], axis) / getattr(got[0.010], axis)
        simus = _reference_at(0.025, key) / _reference_at(0.010, key)
        assert twin == pytest.approx(simus, rel=0.2), axis


def _unshadowed_muscle_db(frame, dynamic_range: float) -> list[tuple[float, float]]:
    """(depth, mean muscle level in dB) per 5 mm band from 5 to 45 mm, over muscle pixels
    with no bone or lumen above them in their scanline, clear of the aperture's edges."""
    t = frame.tissue
    above_bone = np.cumsum(t == BONE, axis=0) == 0
    above_lumen = np.cumsum(frame.vessel_mask, axis=0) == 0
    ok = (t == MUSCLE) & above_bone & above_lumen
    ok[:, :60] = ok[:, -60:] = False
    power = 10 ** ((frame.image.astype(float) / 255.0 - 1.0) * dynamic_range / 10.0)
    out = []
    for top in np.arange(0.005, 0.045, 0.005):
        rows = slice(int(round(top / PX)), int(round((top + 0.005) / PX)))
        sel = ok[rows]
        if sel.sum() > 2000:
            out.append((float(top + 0.0025), float(10 * np.log10(power[rows][sel].mean()))))
    return out


@pytest.mark.parametrize("x", [-0.12, 0.05])
def test_the_tgc_keeps_the_tissue_level_within_3_db_over_depth(x, upper_arm):
    frame = upper_arm if x == -0.12 else _pressed_frame(x)
    levels = _unshadowed_muscle_db(frame, UltrasoundConfig().dynamic_range)
    depths = [d for d, _ in levels]
    assert min(depths) < 0.012 and max(depths) > 0.035, depths  # the test spans the depths it claims
    db = np.array([v for _, v in levels])
    assert db.max() - np.median(db) < 3.0 and np.median(db) - db.min() < 3.0, levels


@pytest.mark.parametrize("x", [-0.12, -0.05, 0.05])
def test_side_lobes_and_clutter_haze_the_lumen(x, upper_arm):
    frame = upper_arm if x == -0.12 else _pressed_frame(x)
    lumen = frame.image[frame.vessel_mask]
    assert lumen.size > 300
    assert np.mean(lumen == 0) < 0.05
    # ... and it stays an anechoic region: well below the muscle around it
    rows, cols = np.nonzero(frame.vessel_mask)
    around = frame.image[rows.min():rows.max(), :][frame.tissue[rows.min():rows.max(), :] == MUSCLE]
    assert np.median(around.astype(float)) - np.median(lumen.astype(float)) > 15 * 255 / 60


def test_the_aperture_edge_falls_off_as_the_reference():
    # power ∝ the elements a scanline sums: exponent 1 on the cut-off apertures' fractions
    gamma, rms = edge_fall_off_exponent()
    assert 0.7 < gamma < 1.3 and rms < 2.5  # rms: a 3 mm-deep mean of one line's speckle is ±1-2 dB
    for e in REF["edge"]:
        model = edge_fall_off_db(REF, np.array([e["depth_m"]]), np.asarray(e["lines_x_m"]))[0]
        resid = np.asarray(e["level_db"]) - model
        assert abs(resid.mean()) < 1.5, e["depth_m"]
        assert model[-1] < -4.0  # the last scanline well below the middle's level
    # and the renderer applies it, per frame, from the elements on the array and on the skin
    x = np.linspace(-0.01875, 0.01875, 375)
    depths = np.array([0.010, 0.025, 0.045])
    k = row_kernels(tuple(depths.tolist()), PX, tuple(x.tolist()))
    out = np.empty((3, 375), dtype=np.float32)
    aperture_power(np.ones(375, bool), k.rx_half_px, k.tx_half_px, k.array_ext_px, 0, out)
    want = 10 ** (edge_fall_off_geometry_db(REF, depths, x) / 10)
    np.testing.assert_allclose(out, want, atol=0.03)
    assert np.all(out[:, 187] == 1.0) and np.all(out[:, 0] < 0.4)


def test_lines_beside_lost_contact_lose_the_elements_off_the_skin():
    x = np.linspace(-0.01875, 0.01875, 375)
    k = row_kernels((0.020,), PX, tuple(x.tolist()))
    coupled = np.ones(375, bool)
    coupled[250:] = False  # the right third lifted off the skin
    out = np.empty((1, 375), dtype=np.float32)
    aperture_power(coupled, k.rx_half_px, k.tx_half_px, k.array_ext_px, 0, out)
    f = out[0]
    assert f[100] == pytest.approx(1.0)  # far from the lifted part: every element on the skin
    assert f[249] == pytest.approx(0.25, abs=0.05)  # at the boundary: half of each aperture off the skin
    assert f[250 + k.tx_half_px + 1] == 0.0  # the transmit sub-aperture wholly in air: nothing enters
    assert np.all(np.diff(f[150:300]) <= 1e-6)


def test_a_gaussian_resolution_overrides_the_calibrated_psf(upper_arm):
    cfg = UltrasoundConfig(axial_resolution=3e-4, lateral_resolution=6e-4)
    frame = _pressed_frame(-0.12, config=cfg)
    for d in (0.010, 0.025):
        s = _muscle_speckle(frame, d)
        assert s.axial == pytest.approx(3e-4, rel=0.2) and s.lateral == pytest.approx(6e-4, rel=0.2)
    with pytest.raises(ValueError, match="axial_resolution"):
        UltrasoundConfig(axial_resolution=5e-5)
    with pytest.raises(ValueError, match="clutter_db"):
        UltrasoundConfig(clutter_db=3.0)


def test_the_table_is_what_the_calibration_script_computes():
    pytest.importorskip("pymust")
    from concurrent.futures import ProcessPoolExecutor

    import simus_reference  # scripts/ is on sys.path (tests/conftest.py)

    with ProcessPoolExecutor(max_workers=1) as pool:
        (got,) = simus_reference.point_targets(pool, sets=((0.015,),))
    want = next(p for p in REF["point_targets"] if p["depth_m"] == 0.015)
    for key in ("axial_fwhm_m", "lateral_fwhm_m", "speckle_axial_fwhm_m", "speckle_lateral_fwhm_m"):
        assert got[key] == pytest.approx(want[key], rel=0.02), key
    assert got["energy_db"] == pytest.approx(want["energy_db"], abs=0.2)


def test_a_probe_keeps_its_aperture_only_while_the_coupling_is_unchanged():
    # the renderer reuses the aperture weights while the same scanlines touch the skin:
    # frames with the contact changing in between must equal a new probe's frames
    from russ_sim.training.bmode_sweeps import BModeSweepRenderer
    from russ_sim.transforms import axis_rotation

    r = BModeSweepRenderer(((0, 60.0),))
    probe = r.probes[0]
    x = -0.05
    y = float(PH.artery_centerline(np.array([x]))[0, 1])
    skin = float(PH.top_height(x, y)[0, 0])
    down = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x_p along the arm, z_p into it
    couplings = []
    for roll_deg in (0.0, 14.0, 0.0, -14.0, -14.0):
        R = axis_rotation(down[:, 0], np.radians(roll_deg)) @ down
        r.place(np.array([x, y, skin - 0.002]), R, 0.002)
        frame = probe.render(r.data)
        fresh = UltrasoundProbe(r.model, probe.config, ct=probe.ct).render(r.data)
        np.testing.assert_array_equal(frame.image, fresh.image)
        couplings.append(int(frame.coupled.sum()))
    assert couplings[0] == 375 and couplings[1] < 375 and couplings[3] < 375 and couplings[1] != couplings[3]
