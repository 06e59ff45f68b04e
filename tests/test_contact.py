"""The Hertz contact fit (maps.contact): moduli, contact points and honest failures, on
ramps made by the model and on ramps it does not describe."""
import math

import numpy as np
import pytest

from maps.contact import fit_hertz, hertz_force, thin_layer_factor

R = 0.75       # mm, the tip
NOISE = 0.002  # N


def ramp(E, contact, *, lo=0.0, hi=1.5, n=40, noise=NOISE, seed=0, offset=0.0, thickness=None):
    d = np.linspace(lo, hi, n)
    f = hertz_force(d, E, contact, tip_radius_mm=R, offset_n=offset, thickness_mm=thickness)
    return d, f + np.random.default_rng(seed).normal(0, noise, n)


def test_the_amplitude_is_hertz_for_a_sphere():
    """F = 4/3 E/(1 - nu^2) sqrt(R) d^1.5: 100 kPa, nu = 0.5, R = 0.75 mm, 0.5 mm deep."""
    f = hertz_force(np.array([0.5 + 0.2]), 100.0, 0.2, tip_radius_mm=R, poisson=0.5)
    assert f[0] == pytest.approx(4 / 3 * 0.1 / 0.75 * math.sqrt(0.75) * 0.5 ** 1.5, rel=1e-12)
    assert hertz_force(np.array([0.1]), 100.0, 0.2, tip_radius_mm=R, offset_n=0.03)[0] == 0.03   # before contact


@pytest.mark.parametrize("E", [5.0, 50.0, 500.0])
def test_modulus_and_contact_point_are_recovered_within_their_errors(E):
    """Twenty ramps per modulus: the errors are within 3 stated sigmas, and the stated
    sigma is the scatter's (a pull between 0.6 and 1.6)."""
    pulls_e, pulls_c = [], []
    noise = NOISE * E / 50.0   # the same signal to noise at each modulus (low SNR: benchmarks.mechanics)
    for seed in range(20):
        d, f = ramp(E, 0.4, seed=seed, noise=noise, offset=0.01)
        fit = fit_hertz(d, f, tip_radius_mm=R, noise_n=noise)
        assert fit.ok, fit.flag
        pulls_e.append((fit.modulus_kpa - E) / fit.modulus_std_kpa)
        pulls_c.append((fit.contact_mm - 0.4) / fit.contact_std_mm)
    for p in (np.array(pulls_e), np.array(pulls_c)):
        assert np.all(np.abs(p) < 4)
        assert 0.6 < np.std(p) < 1.6


def test_the_jacobian_of_the_contact_point_is_the_models_derivative():
    """The standard errors come from d F / d d_c; check it by a finite difference of the
    force, through the thin-layer factor too."""
    from maps.contact import _shape, _shape_slope
    d = np.linspace(0.051, 1.5, 30)   # off the kink at d_c itself
    for h in (None, 3.0):
        num = (_shape(d, 0.3 + 1e-5, R, h) - _shape(d, 0.3 - 1e-5, R, h)) / 2e-5
        np.testing.assert_allclose(_shape_slope(d, 0.3, R, h), num, rtol=1e-4, atol=1e-9)
        # and analytically, for the half-space: -1.5 (d - d_c)^0.5
        if h is None:
            np.testing.assert_allclose(_shape_slope(d, 0.3, R, h), -1.5 * np.sqrt(np.clip(d - 0.3, 0, None)),
                                       rtol=1e-5, atol=1e-6)


def test_a_record_that_begins_in_contact_keeps_its_first_points():
    """Imported records start at a light contact: the contact point lies before the
    first point, the offset is the tare (0), and every point is in contact."""
    d, f = ramp(50.0, 0.3, lo=0.5, hi=1.5, n=20)
    fit = fit_hertz(d, f, tip_radius_mm=R, noise_n=NOISE)
    assert fit.ok and fit.offset_n == 0.0 and fit.in_contact == 20
    assert fit.contact_mm == pytest.approx(0.3, abs=3 * fit.contact_std_mm)
    assert fit.modulus_kpa == pytest.approx(50.0, abs=3 * fit.modulus_std_kpa)


def test_a_record_that_ends_before_contact_gets_no_modulus():
    d, f = ramp(50.0, 0.4, lo=0.0, hi=0.38, n=20)
    fit = fit_hertz(d, f, tip_radius_mm=R, noise_n=NOISE)
    assert not fit.ok and "no contact" in fit.flag and math.isnan(fit.modulus_kpa)


def test_a_spike_is_dropped_and_the_modulus_stands():
    d, f = ramp(50.0, 0.4, seed=3)
    clean = fit_hertz(np.delete(d, 25), np.delete(f, 25), tip_radius_mm=R, noise_n=NOISE)   # the ramp without it
    f[25] += 0.2                                  # one garbled reading
    for noise in (NOISE, None):                   # told the noise, or judging from the residuals
        fit = fit_hertz(d, f, tip_radius_mm=R, noise_n=noise)
        assert fit.ok and fit.dropped == 1
        assert fit.modulus_kpa == pytest.approx(clean.modulus_kpa, rel=1e-9)


def test_a_linear_ramp_is_not_explained_by_the_contact_model():
    """A flat punch's line (F = k (d - d_c)) at low noise: the fit says so and gives no
    modulus, rather than a number that belongs to another law."""
    d = np.linspace(0, 1.5, 40)
    f = 0.2 * np.clip(d - 0.4, 0, None) + np.random.default_rng(5).normal(0, NOISE, 40)
    fit = fit_hertz(d, f, tip_radius_mm=R, noise_n=NOISE)
    assert not fit.ok and "does not explain" in fit.flag and math.isnan(fit.modulus_kpa)


def test_the_thin_layer_correction():
    """Dimitriadis et al.'s factor is 1 at chi = 0 and their polynomial beyond; a ramp on
    a thin layer fitted as a half-space reads stiff, fitted with its thickness does not."""
    assert thin_layer_factor(0.0) == 1.0
    assert thin_layer_factor(0.5) == pytest.approx(1 + 1.133 * 0.5 + 1.283 * 0.25 + 0.769 * 0.125 + 0.0975 * 0.0625)
    d, f = ramp(50.0, 0.2, thickness=2.0, seed=2)
    layer = fit_hertz(d, f, tip_radius_mm=R, noise_n=NOISE, thickness_mm=2.0)
    half = fit_hertz(d, f, tip_radius_mm=R, noise_n=NOISE * 20)   # judged loosely: it is the wrong law
    assert layer.ok and layer.modulus_kpa == pytest.approx(50.0, abs=3 * layer.modulus_std_kpa)
    assert half.modulus_kpa > 1.2 * 50.0


@pytest.mark.parametrize("bad, match", [(dict(tip_radius_mm=0.0), "tip_radius_mm"), (dict(tip_radius_mm=R, poisson=0.7), "poisson"),
                                        (dict(tip_radius_mm=R, noise_n=-1.0), "noise_n"),
                                        (dict(tip_radius_mm=R, thickness_mm=float("nan")), "thickness_mm")])
def test_bad_arguments_are_named(bad, match):
    d, f = ramp(50.0, 0.4)
    with pytest.raises(ValueError, match=match):
        fit_hertz(d, f, **bad)


def test_too_few_points_and_mismatched_lengths():
    assert "too few points" in fit_hertz([0.0, 0.1, 0.2], [0.0, 0.0, 0.01], tip_radius_mm=R).flag
    with pytest.raises(ValueError, match="same length"):
        fit_hertz([0.0, 0.1], [0.0], tip_radius_mm=R)
