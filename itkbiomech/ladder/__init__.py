"""The registration ladder of the thesis' chapter 5 on any study: FEM, FFD and FEM+FFD, judged side by side.

:func:`register_study` registers the source scan of a study folder to each
of its targets three ways (the FE model alone, elastix's B-spline FFD
alone, and the FE model refined by the FFD) and writes, per target and
method, the transform (``.h5``), its displacement field with the body mask,
the warped source, the Jacobian determinant with its folding count, and a
thesis-style table (block matching mean +- SE, CENT / SMAD / DICE per
lesion, paired tests between the methods) in ``summary.json`` and a report
with figures (``itkbiomech register``). The FE model is the study's
recorded one or the model a diagnosis extended it to; with a truth field (a
digital phantom's), every method's error against it is measured too.

Layer: imports the study folders, the model layer, the registration,
metrics and transform layers; nothing above them.
"""

from .run import METHODS, MODELS, LadderSettings, register_study

__all__ = ["METHODS", "MODELS", "LadderSettings", "register_study"]
