"""Estimator modules, the joint law of their errors, and the uncertainty interfaces.

The position and velocity estimators each publish a calibrated marginal report. Their
errors are dependent (:mod:`estimators.laws`, :mod:`estimators.copulas`); an uncertainty
interface (:mod:`estimators.interfaces`) turns the two marginal reports into a predictive
law (:mod:`estimators.predictions`) of the composed future position, whose variance is the
paper's Eq. 3 (:mod:`estimators.composition`).
"""

from estimators.interfaces import (
    INTERFACES,
    PAPER_INTERFACES,
    Evidence,
    Interface,
    available_interfaces,
    canonical_interface_name,
    make_interface,
    parse_interface_name,
)
from estimators.laws import GaussianErrorLaw, make_error_law
from estimators.modules import MarginalReport, PositionEstimator, VelocityEstimator
from estimators.predictions import EmpiricalPrediction, GaussianPrediction

__all__ = [
    "INTERFACES",
    "PAPER_INTERFACES",
    "EmpiricalPrediction",
    "Evidence",
    "GaussianErrorLaw",
    "GaussianPrediction",
    "Interface",
    "MarginalReport",
    "PositionEstimator",
    "VelocityEstimator",
    "available_interfaces",
    "canonical_interface_name",
    "make_error_law",
    "make_interface",
    "parse_interface_name",
]
