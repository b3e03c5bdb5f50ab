"""Diagnosis: from the error field of a simulation to ranked causes, an extended model and the measured gain."""

from .candidates import Candidate, CandidateFit, candidates_for, fit_candidate
from .model import ModelSpec, baseline_spec, build_problem, model_mesh, simulate
from .run import Diagnosis, DiagnosisSettings, Executor, diagnose

__all__ = ["Candidate", "CandidateFit", "candidates_for", "fit_candidate", "ModelSpec", "baseline_spec",
           "build_problem", "model_mesh", "simulate", "Diagnosis", "DiagnosisSettings", "Executor", "diagnose"]
