"""Velocity drive: the reference model's H_d obeys Theorem 1 when the arm follows the twist (issue 9)."""

from __future__ import annotations

import numpy as np
import pytest
from tests.arms import ARMS, get_arm

from geoservo.control.servo_law import LawState, ServoLaw, SpeedLimits
from geoservo.robot import compute_terms, forward_kinematics


def _kinematic_run(
    with_mt_rate: bool, steps: int = 1500, dt: float = 0.004, name: str = "xarm6"
) -> tuple[np.ndarray, np.ndarray]:
    """An arm that follows the commanded body twist exactly (q += dt J_b^-1 xi; on a redundant
    arm through the pseudo-inverse, as its velocity servo does): returns H_d per step and the
    dissipation -xi^T K_d xi per step."""
    case = get_arm(name)
    arm = case.model()
    data = arm.create_data()
    target = forward_kinematics(arm, data, case.target_q)
    law = ServoLaw(drive="velocity", dt=dt, limits=SpeedLimits(10.0, 10.0, 10.0))  # unsaturated
    q = case.initial_q["pose3"].copy()
    state = LawState()
    Hd, diss = [], []
    for _ in range(steps):
        terms = compute_terms(arm, data, q, np.zeros(arm.nq))
        if not with_mt_rate:
            state = LawState(state.xi_ref, None)  # the reference model before issue 9
        cmd, state = law.step(terms, target, state)
        assert not cmd.saturated
        Hd.append(cmd.H_d)
        diss.append(-float(state.xi_ref @ law.gains.Kd @ state.xi_ref))
        q = q + dt * terms.joint_speed_inverse @ cmd.twist
    return np.array(Hd), np.array(diss)


@pytest.mark.parametrize("name", ARMS)
def test_reference_model_energy_balance_with_the_rate_of_Mt(name: str) -> None:
    Hd, diss = _kinematic_run(True, name=name)
    assert Hd[-1] < 1e-3 * Hd[0]
    rises = np.diff(Hd)
    assert rises.max() < 1e-6 * Hd[0]  # non-increasing, to the discretisation
    # and the balance dH_d = -xi^T K_d xi dt holds per step to O(dt)
    err = np.abs(rises - 0.004 * diss[1:])
    assert err.max() < 0.05 * np.abs(0.004 * diss).max()


def test_leaving_out_the_rate_of_Mt_breaks_the_balance_measurably() -> None:
    """Energy closure H_d(0) - H_d(T) = sum of xi^T K_d xi dt: with the 1/2 Mt_dot xi term to
    1e-3 of H_d(0) (measured 1.3e-4); without it (the law before issue 9) off by > 1 %
    (measured 2.7 %), though H_d still falls (dissipation dominates here)."""
    dt = 0.004
    for with_rate, lo, hi in ((True, 0.0, 1e-3), (False, 1e-2, 1.0)):
        Hd, diss = _kinematic_run(with_rate)
        closure = abs(Hd[0] - Hd[-1] + dt * diss[:-1].sum()) / Hd[0]
        assert lo < closure < hi, (with_rate, closure)
        assert np.diff(Hd).max() < 1e-6 * Hd[0]
