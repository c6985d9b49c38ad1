"""Estimator modules, the joint law of their errors, and the uncertainty interfaces.

The position and velocity estimators each publish a calibrated marginal report. Their
errors are dependent (:mod:`estimators.dependence`); an uncertainty interface
(:mod:`estimators.interfaces`) turns the two marginal reports into a predictive law of the
composed future position.
"""

from estimators.dependence import GaussianErrorLaw
from estimators.interfaces import (
    INTERFACES,
    PAPER_INTERFACES,
    Evidence,
    GaussianPrediction,
    Interface,
    available_interfaces,
    canonical_interface_name,
    make_interface,
    parse_interface_name,
)
from estimators.modules import MarginalReport, PositionEstimator, VelocityEstimator

__all__ = [
    "INTERFACES",
    "PAPER_INTERFACES",
    "Evidence",
    "GaussianErrorLaw",
    "GaussianPrediction",
    "Interface",
    "MarginalReport",
    "PositionEstimator",
    "VelocityEstimator",
    "available_interfaces",
    "canonical_interface_name",
    "make_interface",
    "parse_interface_name",
]
