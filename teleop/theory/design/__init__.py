"""Gain design for ``didi``: minimise r_A subject to Theorem 2 (corrected) and the sampled loop.

The problem, and why each reduction is exact: ``problem`` (its module doc). Stage 1, the
relaxation (a supremum): ``relax``. Stage 2, finite gains at a fixed sigma_hat: ``realize``.
The public ``design()`` and the searches built on it: ``search``.
"""

from teleop.theory.design.problem import (
    MARGIN_CONDITIONS,
    PARAM_NAMES,
    DesignSpec,
    Evaluation,
    evaluate,
)
from teleop.theory.design.relax import Relaxation, relaxation
from teleop.theory.design.search import (
    Design,
    best_r_A,
    certificate_inputs,
    design,
    gains_from_scalars,
    min_rate_for,
    min_torque_bound,
)

__all__ = [
    "MARGIN_CONDITIONS", "PARAM_NAMES", "Design", "DesignSpec", "Evaluation", "Relaxation",
    "best_r_A", "certificate_inputs", "design", "evaluate",
    "gains_from_scalars", "min_rate_for", "min_torque_bound", "relaxation",
]
