"""The servo control laws (loop_core.servo.control): signs, sign(0) = 1, fixed points, units."""

from __future__ import annotations

import numpy as np
import pytest

from loop_core.servo.control import (heading_misalignment, is_aligned, mm_to_pixels,
                                     pixels_to_mm, rotational_error, rotational_error_sym, sign1,
                                     translational_error, velocity_command)

ANGLES = np.linspace(-2 * np.pi, 2 * np.pi, 721)


def test_sign1_is_one_at_zero():
    assert sign1(0.0) == 1.0 and sign1(-0.0) == 1.0
    np.testing.assert_array_equal(sign1([-2.0, -1e-300, 0.0, 3.0]), [-1, -1, 1, 1])


def test_plain_law_values_and_signs():
    assert rotational_error(0.0) == 0.0
    # sin(pi) is 1.2e-16 and sin(-pi) is -1.2e-16 in floats: both are the exact zero, sign 1.
    assert rotational_error(np.pi) == pytest.approx(2.0)
    assert rotational_error(-np.pi) == pytest.approx(2.0)
    assert rotational_error(np.pi / 2) == pytest.approx(1.0)
    assert rotational_error(-np.pi / 2) == pytest.approx(-1.0)
    e = rotational_error(ANGLES)
    s = np.sin(ANGLES)
    away = np.abs(s) > 1e-9
    np.testing.assert_array_equal(np.sign(e[away]), np.sign(s[away]))  # e has the sign of sin t
    np.testing.assert_allclose(e, np.sign(s + (np.abs(s) < 1e-12)) * (1 - np.cos(ANGLES)), atol=1e-12)


def test_plain_law_has_one_fixed_point_and_is_quadratic_near_it():
    zeros = ANGLES[np.abs(rotational_error(ANGLES)) < 1e-12]
    np.testing.assert_allclose(np.mod(zeros + 0.1, 2 * np.pi) - 0.1, 0.0, atol=1e-12)
    t = np.array([1e-3, -1e-3])
    np.testing.assert_allclose(rotational_error(t), t * np.abs(t) / 2, rtol=1e-3)


def test_symmetric_law_fixed_points_at_zero_and_pi_and_flip_invariance():
    for t in (0.0, np.pi, -np.pi, 2 * np.pi):
        assert abs(rotational_error_sym(t)) < 1e-12
    smooth = np.abs(np.cos(ANGLES)) > 1e-6  # it jumps from +1 to -1 at pi/2 + k pi
    np.testing.assert_allclose(rotational_error_sym(ANGLES + np.pi)[smooth],
                               rotational_error_sym(ANGLES)[smooth], atol=1e-9)
    # The plain law is not flip invariant: that is the paper's failure on symmetric parts.
    assert not np.allclose(rotational_error(ANGLES + np.pi), rotational_error(ANGLES), atol=1e-3)
    # Positive on (0, pi/2) and (pi, 3pi/2): turns towards 0 or pi, whichever is nearer.
    assert rotational_error_sym(0.3) > 0 and rotational_error_sym(np.pi + 0.3) > 0
    assert rotational_error_sym(-0.3) < 0 and rotational_error_sym(np.pi - 0.3) < 0
    t = np.array([1e-3, -1e-3, np.pi + 1e-3])
    np.testing.assert_allclose(rotational_error_sym(t), [1e-3, -1e-3, 1e-3], rtol=1e-3)


@pytest.mark.parametrize("law, goals", [(rotational_error, [0.0]),
                                        (rotational_error_sym, [0.0, np.pi])])
def test_iterating_the_law_converges_to_its_goals(law, goals):
    """The closed loop ``theta <- theta - K e(theta)`` (a positive omega lowers theta) reaches a
    goal from every start; the plain law from everywhere to 0."""
    theta = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    for _ in range(400):
        theta = theta - 1.0 * law(theta)
    dist = np.min([np.abs(np.angle(np.exp(1j * (theta - g)))) for g in goals], axis=0)
    assert dist.max() < np.radians(0.5)


def test_positive_omega_reduces_both_errors_near_the_goal():
    for law in (rotational_error, rotational_error_sym):
        for t in (0.4, -0.4, 2.0, -2.0):
            e = law(t)
            omega = 0.1 * e
            assert abs(law(t - omega)) < abs(e)  # theta -> theta - omega


def test_translation_and_units():
    e = translational_error([[330.0, 230.0]], [320.0, 240.0])
    np.testing.assert_allclose(e, [[10.0, -10.0]])
    np.testing.assert_allclose(pixels_to_mm(e, 1.25), [[8.0, -8.0]])
    np.testing.assert_allclose(mm_to_pixels(pixels_to_mm(e, 0.7), 0.7), e)
    with pytest.raises(ValueError, match="px_per_mm"):
        pixels_to_mm(e, 0.0)
    v, omega = velocity_command([330.0, 230.0], 0.5, [320.0, 240.0], 1.25, k_t=0.5, k_theta=2.0)
    np.testing.assert_allclose(v, [4.0, -4.0])
    assert omega == pytest.approx(2.0 * rotational_error(0.5))
    _, omega_sym = velocity_command([330.0, 230.0], np.pi + 0.5, [320.0, 240.0], 1.25, 0.5, 2.0, True)
    assert omega_sym == pytest.approx(2.0 * np.sin(0.5))


def test_alignment_tolerances():
    tol = np.radians(3)
    assert is_aligned([1.0, 1.0], 0.01, 2.0, tol)
    assert not is_aligned([3.0, 0.0], 0.01, 2.0, tol)
    assert is_aligned([0.0, 0.0], 2 * np.pi - 0.01, 2.0, tol)
    assert not is_aligned([0.0, 0.0], np.pi, 2.0, tol)
    assert is_aligned([0.0, 0.0], np.pi + 0.01, 2.0, tol, symmetric=True)
    assert heading_misalignment(np.pi - 0.2, True) == pytest.approx(0.2)
    assert heading_misalignment(np.pi - 0.2, False) == pytest.approx(np.pi - 0.2)
