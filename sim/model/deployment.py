"""Conditions of an experiment and the interfaces they deploy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators import Evidence, Interface, MarginalReport, make_interface
from sim.model.randomness import calibration_normals
from sim.options import check_value


@dataclass(frozen=True)
class Condition:
    """One closed-loop condition: the error correlation, the interface and the threshold.

    Raises:
        ValueError: rho outside [-1, 1], alpha outside (0, 1), or an interface that is not
            a name.
    """

    rho: float
    interface: str
    alpha: float

    def __post_init__(self) -> None:
        check_value("Condition.rho", self.rho, lo=-1.0, hi=1.0)
        check_value("Condition.alpha", self.alpha, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
        if not isinstance(self.interface, str):
            raise ValueError(f"Condition.interface: {self.interface!r} is not a name")


def calibration_errors(law, seed: int, n_cal: int, key: tuple[int, ...] = ()) -> np.ndarray:
    """The (n_cal, 2) calibration errors (e_p, e_v) for `law`, from the calibration stream
    (of a scene's obstacle axis `key` = (obstacle, axis); see `calibration_normals`)."""
    z = calibration_normals(seed, n_cal, key)
    e_p, e_v = law.from_standard_normals(z[:, 0], z[:, 1])
    return np.column_stack([e_p, e_v])


def deploy_interface(name: str, law, seed: int, n_cal: int, key: tuple[int, ...] = ()) -> Interface:
    """Build interface `name` as deployed under the error law `law`.

    The oracle is told the true rho; the empirical and conformal interfaces are fitted on
    n_cal calibration errors of this law (any error law with `from_standard_normals`)
    drawn from their own stream (`key`: a scene's (obstacle, axis); () is section 4's).
    """
    reports = MarginalReport(law.sigma_p, law.sigma_v)
    errors = calibration_errors(law, seed, n_cal, key)
    evidence = Evidence(rho=law.rho, calibration_errors=errors)
    return make_interface(name, reports, evidence)
