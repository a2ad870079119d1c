"""Omega from Eq. 11: symmetric, PSD, trace 1 and finite whatever Theta is; equal to the textbook
formula where that is defined; the exact minimizer it claims to be; Omega^-1 bounded."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_ros.core import omega as om


def assert_valid_omega(omega: np.ndarray, n: int, floor: float = om.DEFAULT_FLOOR) -> None:
    assert omega.shape == (n, n)
    assert np.all(np.isfinite(omega))
    np.testing.assert_allclose(omega, omega.T, rtol=0, atol=1e-15)
    assert abs(np.trace(omega) - 1.0) < 1e-12
    eig = np.linalg.eigvalsh(omega)
    assert eig.min() >= floor * (1 - 1e-9)


def textbook_omega(theta: np.ndarray) -> np.ndarray:
    root = scipy.linalg.sqrtm(theta.T @ theta).real
    return root / np.trace(root)


CASES = {
    "random": np.random.default_rng(0).normal(size=(30, 3)),
    "zero": np.zeros((30, 3)),
    "rank_one": np.outer(np.random.default_rng(1).normal(size=30), [1.0, -2.0, 0.5]),
    "one_zero_column": np.column_stack([np.random.default_rng(2).normal(size=(30, 2)),
                                        np.zeros(30)]),
    "tiny": np.random.default_rng(3).normal(size=(30, 3)) * 1e-150,
    "huge": np.random.default_rng(4).normal(size=(30, 3)) * 1e150,
    "mixed_scales": np.random.default_rng(5).normal(size=(30, 3)) * np.array([1e100, 1.0, 1e-100]),
    "single_entry": np.eye(30, 3) * np.array([[0.0, 3.0, 0.0]]),
    "denormal": np.full((30, 3), 5e-324),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_omega_is_symmetric_psd_trace_one_finite(name: str) -> None:
    theta = CASES[name]
    rel = om.relationship(theta)
    assert_valid_omega(rel.omega, 3)
    inv = rel.omega_inv
    assert np.all(np.isfinite(inv))
    assert np.linalg.eigvalsh(inv).max() <= 1.0 / om.DEFAULT_FLOOR * (1 + 1e-9)
    np.testing.assert_allclose(rel.omega @ inv, np.eye(3), atol=1e-6)


def test_zero_theta_gives_unrelated_identity_over_n() -> None:
    np.testing.assert_array_equal(om.omega_from_theta(np.zeros((10, 4))), np.eye(4) / 4)


def test_matches_textbook_formula_when_well_conditioned() -> None:
    theta = np.random.default_rng(7).normal(size=(50, 4))
    np.testing.assert_allclose(om.omega_from_theta(theta), textbook_omega(theta), atol=1e-9)


def test_scale_invariant() -> None:
    theta = np.random.default_rng(8).normal(size=(20, 3))
    base = om.omega_from_theta(theta, eps=0.0)
    for scale in (1e-120, 1e-3, 1e5, 1e120):
        np.testing.assert_allclose(om.omega_from_theta(theta * scale, eps=0.0), base, atol=1e-12)


def test_rank_one_direction_is_floored_not_singular() -> None:
    theta = CASES["rank_one"]
    omega = om.omega_from_theta(theta, eps=0.0, floor=1e-4)
    eig = np.linalg.eigvalsh(omega)
    np.testing.assert_allclose(eig[:2], [1e-4, 1e-4], rtol=1e-9)
    assert abs(eig.sum() - 1.0) < 1e-12


def _smoothed_objective(theta: np.ndarray, omega: np.ndarray, eps: float) -> float:
    inv = np.linalg.inv(omega)
    return float(np.trace(theta @ inv @ theta.T) + eps * np.trace(inv))


def test_eq11_minimizes_the_smoothed_relationship_term() -> None:
    """Eq. 11 with eps is the argmin of tr(Theta Omega^-1 Theta^T) + eps tr(Omega^-1) over trace-1
    PD Omega: no random competitor does better."""
    rng = np.random.default_rng(9)
    theta = rng.normal(size=(12, 3))
    eps = 1e-3
    best = _smoothed_objective(theta, om.omega_from_theta(theta, eps=eps), eps)
    for _ in range(200):
        a = rng.normal(size=(3, 3))
        other = a @ a.T + 1e-3 * np.eye(3)
        other /= np.trace(other)
        assert _smoothed_objective(theta, other, eps) >= best - 1e-12


@settings(max_examples=60, deadline=None)
@given(
    d=st.integers(1, 12),
    n=st.integers(1, 5),
    log_scale=st.floats(-200, 200),
    rank=st.integers(0, 5),
    seed=st.integers(0, 2**31),
)
def test_property_valid_for_any_theta(d: int, n: int, log_scale: float, rank: int, seed: int
                                      ) -> None:
    rng = np.random.default_rng(seed)
    r = min(rank, d, n)
    theta = rng.normal(size=(d, r)) @ rng.normal(size=(r, n)) if r else np.zeros((d, n))
    theta = theta * 10.0**log_scale
    floor = min(om.DEFAULT_FLOOR, 0.5 / n)
    assert_valid_omega(om.omega_from_theta(theta, floor=floor), n, floor)


def test_bad_arguments_are_refused_by_name() -> None:
    theta = np.ones((4, 2))
    with pytest.raises(ValueError, match="omega_eps"):
        om.relationship(theta, eps=-1.0)
    with pytest.raises(ValueError, match="omega_floor"):
        om.relationship(theta, floor=0.5)
    with pytest.raises(ValueError, match="NaN"):
        om.relationship(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="d x N"):
        om.relationship(np.ones(3))
