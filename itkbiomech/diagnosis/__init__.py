"""Diagnosis: from the error field of a simulation to ranked causes, an extended model and the measured gain.

Layers, bottom up: :mod:`~itkbiomech.diagnosis.evidence` (block
correspondences and residuals between a model and the measured scans),
:mod:`~itkbiomech.diagnosis.candidates` (the model extensions and their
fits), :mod:`~itkbiomech.diagnosis.run` (the stages of :func:`diagnose`). The
models themselves come from :mod:`itkbiomech.model`.
"""

from .candidates import Candidate, CandidateFit, candidates_for, fit_candidate
from .run import Diagnosis, DiagnosisSettings, Executor, diagnose

__all__ = ["Candidate", "CandidateFit", "candidates_for", "fit_candidate", "Diagnosis", "DiagnosisSettings",
           "Executor", "diagnose"]
