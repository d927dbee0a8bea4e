"""Draw the trials of a sweep: pure and seeded, so the same seed gives the same trials anywhere.

Trial ``i`` draws from its own generator, ``numpy.random.default_rng([seed, i])``, in a
fixed order, so a trial does not depend on how many trials or workers there are.

- **Initial offset** (as the paper's poses were drawn: a random rigid motion of the camera
  away from the taught view, with the feature kept in view): a translation of a magnitude
  in the range along a uniformly random direction and a rotation of an angle in the range
  about a uniformly random axis, both in the taught camera frame; the start joint angles
  come from damped least-squares inverse kinematics on the controller's model from the
  taught joint angles. A draw whose start is out of reach, outside the joint limits or
  does not see the whole (moved) feature is drawn again.
- **Feature offset**: a rigid motion of the feature about its own origin (rotation) and
  along a random direction (translation), after teaching.
- **Hand-eye error**: a rigid calibration error ``E`` up to the given sizes, ``T_flange_cam E``
  being what the controller believes.
- Noise, dropout, mass scale (the controller's model against the plant) and camera latency:
  uniform in their ranges.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from geoservo._types import FloatArray
from geoservo.lie import SE3, SO3
from geoservo.robot.model import ArmModel, body_jacobian, damped_inverse, forward_kinematics
from geoservo.sim.scene import feature_in_view
from geoservo.sweep.config import OffsetRange, Range, SweepConfig, SweepError

#: draws of an initial offset before the sweep gives up on a trial
MAX_DRAWS = 200
#: inverse-kinematics iterations and tolerance (norm of the body-twist error)
IK_ITERATIONS = 200
IK_TOLERANCE = 1e-10


@dataclass(frozen=True)
class Trial:
    """One perturbation of the base scenario; every controller runs it (paired trials).

    Attributes:
        index: the trial's number.
        start_q: (6,) start joint angles, rad.
        initial_translation, initial_rotation_deg: the start's offset from the taught view (m, deg).
        noise_sigma_at_1m: depth noise at 1 m, m.
        dropout: fraction of pixels with no reading.
        hand_eye_translation, hand_eye_rotation_deg: size of the calibration error (m, deg).
        hand_eye: (6,) the error ``E`` as its twist ``log(E)`` (m, rad).
        mass_scale: the controller's model mass scale against the plant.
        latency_ms: camera latency, ms.
        feature_translation, feature_rotation_deg: size of the feature's motion (m, deg).
        feature_offset: (4, 4) flattened (16,) feature motion ``D`` in the base frame.
        noise_seed: the seed of this trial's sensor noise.
    """

    index: int
    start_q: tuple[float, ...]
    initial_translation: float
    initial_rotation_deg: float
    noise_sigma_at_1m: float
    dropout: float
    hand_eye_translation: float
    hand_eye_rotation_deg: float
    hand_eye: tuple[float, ...]
    mass_scale: float
    latency_ms: float
    feature_translation: float
    feature_rotation_deg: float
    feature_offset: tuple[float, ...]
    noise_seed: int

    def factors(self) -> dict[str, float]:
        """The sampled factors, one number each (the table's columns)."""
        d = asdict(self)
        for k in ("start_q", "hand_eye", "feature_offset", "index", "noise_seed"):
            d.pop(k)
        return {k: float(v) for k, v in d.items()}

    @property
    def T_feature_offset(self) -> SE3:
        return SE3.from_matrix(np.asarray(self.feature_offset).reshape(4, 4), project=True)

    @property
    def E_hand_eye(self) -> SE3:
        return SE3.exp(np.asarray(self.hand_eye))


def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.standard_normal(3)
    return np.asarray(v / np.linalg.norm(v))


def random_motion(rng: np.random.Generator, spec: OffsetRange) -> tuple[SE3, float, float]:
    """A rigid motion with its translation magnitude (m) and rotation angle (deg) drawn from ``spec``."""
    t = spec.translation.draw(rng)
    a = spec.rotation_deg.draw(rng)
    direction, axis = _unit(rng), _unit(rng)
    return SE3.from_rt(SO3.exp(np.radians(a) * axis), t * direction), t, a


def solve_ik(model: ArmModel, T_goal: SE3, q0: FloatArray) -> FloatArray | None:
    """Joint angles reaching the flange pose ``T_goal`` from ``q0`` (damped least squares), or
    ``None`` if it does not converge or leaves the joint limits."""
    data = model.create_data()
    q = np.asarray(q0, dtype=np.float64).copy()
    for _ in range(IK_ITERATIONS):
        err = (forward_kinematics(model, data, q).inverse() @ T_goal).log()
        if float(np.linalg.norm(err)) < IK_TOLERANCE:
            break
        step = damped_inverse(body_jacobian(model, data, q))[0] @ err
        scale = min(1.0, 0.5 / max(float(np.abs(step).max()), 1e-12))  # at most 0.5 rad a step
        q = q + scale * step
    else:
        return None
    if np.any(q < model.lower_limits) or np.any(q > model.upper_limits):
        return None
    return q


def _value(spec: Range | None, rng: np.random.Generator, default: float) -> float:
    return default if spec is None else spec.draw(rng)


def draw_trial(config: SweepConfig, index: int, model: ArmModel) -> Trial:
    """Trial ``index`` of ``config`` (pure: the same arguments give the same trial).

    Raises:
        SweepError: no initial offset within :data:`MAX_DRAWS` draws is reachable with the
            feature in view (the message names ``sample.initial_offset``).
    """
    rng = np.random.default_rng([config.seed, index])
    base, sample = config.base, config.sample
    q_target = np.asarray(base.target_q, dtype=np.float64)
    T_target = forward_kinematics(model, model.create_data(), q_target)
    X = base.camera.T_flange_cam
    T_cam_target = T_target @ X
    # the feature: taught, then moved about its own origin
    T_feature = base.scene.feature_offset @ base.scene.feature_pose_for(T_cam_target)
    D, f_t, f_a = SE3.identity(), 0.0, 0.0
    if sample.feature_offset is not None:
        M, f_t, f_a = random_motion(rng, sample.feature_offset)
        D = (
            SE3.from_rt(np.eye(3), M.translation)
            @ T_feature
            @ SE3.from_rt(M.rotation, np.zeros(3))
            @ T_feature.inverse()
        )
    T_feature_moved = D @ T_feature
    E, e_t, e_a = SE3.identity(), 0.0, 0.0
    if sample.hand_eye_error is not None:
        E, e_t, e_a = random_motion(rng, sample.hand_eye_error)
    noise = _value(sample.noise_sigma_at_1m, rng, base.noise.sigma_at_1m)
    dropout = _value(sample.dropout, rng, base.noise.dropout)
    mass = _value(sample.mass_scale, rng, base.model.mass_scale)
    latency = _value(sample.latency_ms, rng, base.camera.latency_ms)
    noise_seed = int(rng.integers(0, 2**31 - 1))
    start, i_t, i_a = np.asarray(base.initial[0].q, dtype=np.float64), 0.0, 0.0
    if sample.initial_offset is not None:
        for _ in range(MAX_DRAWS):
            O, i_t, i_a = random_motion(rng, sample.initial_offset)
            T_cam_start = T_cam_target @ O
            whole, _ = feature_in_view(T_cam_start, T_feature_moved, base.scene, base.camera.intrinsics)
            if not whole:
                continue
            q = solve_ik(model, T_cam_start @ X.inverse(), q_target)
            if q is not None:
                start = q
                break
        else:
            raise SweepError(
                f"sample.initial_offset: trial {index}: no start within {MAX_DRAWS} draws is reachable "
                "with the whole feature in view; narrow the ranges"
            )
    return Trial(
        index=index,
        start_q=tuple(float(x) for x in start),
        initial_translation=i_t,
        initial_rotation_deg=i_a,
        noise_sigma_at_1m=noise,
        dropout=dropout,
        hand_eye_translation=e_t,
        hand_eye_rotation_deg=e_a,
        hand_eye=tuple(float(x) for x in E.log()),
        mass_scale=mass,
        latency_ms=latency,
        feature_translation=f_t,
        feature_rotation_deg=f_a,
        feature_offset=tuple(float(x) for x in D.matrix.reshape(-1)),
        noise_seed=noise_seed,
    )


def draw_trials(config: SweepConfig, model: ArmModel | None = None) -> list[Trial]:
    """All the trials of ``config`` (``model``: the base scenario's controller model)."""
    m = model if model is not None else ArmModel.build(config.base.model)
    return [draw_trial(config, i, m) for i in range(config.trials)]


__all__ = ["Trial", "draw_trial", "draw_trials", "random_motion", "solve_ik"]
