"""FFD, FEM and hybrid FEM+FFD registration with elastix (itk-elastix).

Three ways to align a moving (source) image to a fixed (target) image, each
returning one ITK transform that maps fixed-space points to moving-space
points (ITK's resampling convention), the warped moving image and the log:

* :func:`ffd_registration`: elastix alone (by default the multi-level B-spline
  FFD of ``transforms/bspline_ffd.txt``; any list of stages).
* :func:`fem_registration`: the FE transform alone (the pull-back field of the
  FE solution on the fixed grid), no optimisation.
* :func:`hybrid_registration`: the FE transform as elastix's *external*
  initial transform, refined by the FFD; the result is one
  ``CompositeTransform`` that applies the FE field first, then the B-spline.

elastix only takes a displacement-field transform as an external initial
transform (``SetExternalInitialTransform``); its ``initial_transform``
argument silently ignores it, which is why this module sets it explicitly.
"""

from __future__ import annotations

import logging
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, RegistrationError
from ..itk_adapters import image_from_array, image_grid
from ..transform import downcast_transform
from ..warp import warp_image
from .parameters import load_parameter_map

__all__ = ["RegistrationResult", "ffd_registration", "fem_registration", "hybrid_registration",
           "parse_iteration_log", "parameter_object"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RegistrationResult:
    """What a registration returns.

    Attributes
    ----------
    transform : itk.Transform
        Maps fixed-space points (mm) to moving-space points; resampling the
        moving image with it on the fixed grid gives ``warped``.
    warped : itk.Image[itk.F, 3]
        The moving image resampled into the fixed image's grid.
    method : str
        ``"ffd"``, ``"fem"`` or ``"fem+ffd"``.
    log : str
        elastix's log (empty for the FE transform alone).
    metric_history : list of ndarray
        Metric value per iteration, one array per stage and resolution, in
        the order elastix ran them.
    transform_parameter_maps : list of dict
        elastix's final transform parameter maps.
    wall_s : float
        Wall-clock time (s).
    """

    transform: object
    warped: object
    method: str
    log: str = ""
    metric_history: list = field(default_factory=list)
    transform_parameter_maps: list = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def final_metric(self) -> float | None:
        """Last metric value of the last resolution (None without elastix)."""
        return float(self.metric_history[-1][-1]) if self.metric_history and len(self.metric_history[-1]) else None


def parse_iteration_log(text: str) -> list[np.ndarray]:
    """Metric value per iteration from an elastix log, one array per resolution."""
    tables = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("1:ItNr"):
            cols = line.split("\t")
            try:
                mcol = cols.index("2:Metric")
            except ValueError:
                mcol = 1
            vals = []
            i += 1
            while i < len(lines):
                parts = lines[i].split("\t")
                if len(parts) <= mcol or not re.fullmatch(r"\d+", parts[0].strip()):
                    break
                try:
                    vals.append(float(parts[mcol]))
                except ValueError:
                    break
                i += 1
            tables.append(np.array(vals))
            continue
        i += 1
    return tables


def _float_image(image, name):
    import itk

    if type(image).__module__.split(".")[0] != "itk" or not hasattr(image, "GetLargestPossibleRegion"):
        raise InputError(f"{name} must be an itk.Image, got {type(image).__module__}.{type(image).__name__}")
    if image.GetImageDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(f"{name} must be a scalar 3-D image, got {image.GetImageDimension()}-D with "
                         f"{image.GetNumberOfComponentsPerPixel()} components")
    target = itk.Image[itk.F, 3]
    if isinstance(image, target):
        return image
    # elastix is wrapped for float images; intensities are cast, geometry kept.
    return itk.cast_image_filter(image, ttype=(type(image), target))


def _mask_image(mask, name):
    import itk

    if mask is None:
        return None
    if type(mask).__module__.split(".")[0] != "itk":
        raise InputError(f"{name} must be an itk.Image, got {type(mask).__name__}")
    arr = itk.array_view_from_image(mask)
    if not np.any(arr):
        raise InputError(f"{name} is empty (no non-zero voxel)")
    target = itk.Image[itk.UC, 3]
    if isinstance(mask, target):
        return mask

    return image_from_array((arr != 0).astype(np.uint8), image_grid(mask))


def _stage_overrides(stages, overrides):
    if overrides is None:
        return [dict() for _ in stages]
    if not isinstance(overrides, dict):
        raise InputError(f"overrides must be a dict, got {type(overrides).__name__}")
    names = [str(s) for s in stages]
    per_stage = {k: v for k, v in overrides.items() if k in names}
    common = {k: v for k, v in overrides.items() if k not in names}
    out = []
    for n in names:
        extra = per_stage.get(n, {})
        if not isinstance(extra, dict):
            raise InputError(f"overrides[{n!r}] must be a dict of elastix parameters")
        out.append({**common, **extra})
    return out


def parameter_object(stages=("bspline_ffd",), overrides=None):
    """An ``itk.ParameterObject`` of the named stages, with overrides.

    Parameters
    ----------
    stages : sequence of str or Path
        Shipped parameter file names (``"rigid"``, ``"affine"``,
        ``"bspline_ffd"``) or paths, run in this order.
    overrides : dict, optional
        Either ``{key: value}`` for every stage, or ``{stage_name: {key:
        value}}`` per stage (both may be mixed).
    """
    import itk

    if isinstance(stages, (str, Path)):
        stages = [stages]
    stages = list(stages)
    if not stages:
        raise InputError("stages must name at least one elastix parameter file")
    po = itk.ParameterObject.New()
    for stage, extra in zip(stages, _stage_overrides(stages, overrides)):
        po.AddParameterMap(load_parameter_map(stage, extra))
    return po


def _run_elastix(fixed, moving, po, *, method, external=None, fixed_mask=None, moving_mask=None,
                 number_of_threads=None, log_to_console=False, output_directory=None):
    import itk

    fixed_f = _float_image(fixed, "fixed")
    moving_f = _float_image(moving, "moving")
    fmask = _mask_image(fixed_mask, "fixed_mask")
    mmask = _mask_image(moving_mask, "moving_mask")
    tmp = None
    if output_directory is None:
        tmp = tempfile.TemporaryDirectory(prefix="itkbiomech_elastix_")
        outdir = Path(tmp.name)
    else:
        outdir = Path(output_directory)
        outdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        reg = itk.ElastixRegistrationMethod.New(fixed_f, moving_f)
        reg.SetParameterObject(po)
        reg.SetLogToConsole(bool(log_to_console))
        reg.SetLogToFile(True)
        reg.SetOutputDirectory(str(outdir))
        if number_of_threads is not None:
            reg.SetNumberOfThreads(int(number_of_threads))
        if fmask is not None:
            reg.SetFixedMask(fmask)
        if mmask is not None:
            reg.SetMovingMask(mmask)
        if external is not None:
            reg.SetExternalInitialTransform(external)
        log.info("%s: running elastix (%d stage(s)), log in %s", method, po.GetNumberOfParameterMaps(),
                 outdir / "elastix.log")
        try:
            reg.UpdateLargestPossibleRegion()
        except RuntimeError as exc:
            text = _read_log(outdir)
            tail = "\n".join(text.splitlines()[-15:])
            raise RegistrationError(f"elastix failed in {method} registration: {exc}\n--- last lines of "
                                    f"the elastix log ---\n{tail}", log=text) from None
        wall = time.perf_counter() - t0
        text = _read_log(outdir)
        history = parse_iteration_log(text)
        for r, h in enumerate(history):
            if len(h):
                log.info("%s: resolution %d: %d iterations, metric %.6g -> %.6g", method, r, len(h), h[0], h[-1])
        transform = downcast_transform(reg.ConvertToItkTransform(reg.GetCombinationTransform()))
        tpo = reg.GetTransformParameterObject()
        maps = [{k: list(v) for k, v in tpo.GetParameterMap(i).items()}
                for i in range(tpo.GetNumberOfParameterMaps())]
        warped = reg.GetOutput()
        return RegistrationResult(transform=transform, warped=warped, method=method, log=text,
                                  metric_history=history, transform_parameter_maps=maps, wall_s=wall)
    finally:
        if tmp is not None:
            tmp.cleanup()


def _read_log(outdir: Path) -> str:
    p = outdir / "elastix.log"
    return p.read_text(errors="replace") if p.is_file() else ""


def ffd_registration(fixed, moving, *, stages=("bspline_ffd",), overrides=None, fixed_mask=None,
                     moving_mask=None, number_of_threads=None, log_to_console=False,
                     output_directory=None) -> RegistrationResult:
    """Register ``moving`` to ``fixed`` with elastix alone.

    Parameters
    ----------
    fixed, moving : itk.Image
        Scalar 3-D images (cast to float for elastix; geometry honoured).
    stages : sequence of str or Path
        Parameter files run in order (default the multi-level B-spline FFD;
        e.g. ``["affine", "bspline_ffd"]``).
    overrides : dict, optional
        See :func:`parameter_object`.
    fixed_mask, moving_mask : itk.Image, optional
        Where the metric is evaluated (non-zero voxels).
    number_of_threads : int, optional
    log_to_console : bool
        Let elastix print its log (default: the log is captured and returned).
    output_directory : str or Path, optional
        Keep elastix's files there (default: a temporary folder, removed).

    Returns
    -------
    RegistrationResult
    """
    po = parameter_object(stages, overrides)
    return _run_elastix(fixed, moving, po, method="ffd", fixed_mask=fixed_mask, moving_mask=moving_mask,
                        number_of_threads=number_of_threads, log_to_console=log_to_console,
                        output_directory=output_directory)


def _check_transform(fe_transform):
    fe_transform = getattr(fe_transform, "transform", fe_transform)
    if not hasattr(fe_transform, "TransformPoint") or not hasattr(fe_transform, "GetNameOfClass"):
        raise InputError(f"fe_transform must be an ITK transform (for example the pull-back "
                         f"DisplacementFieldTransform of itkbiomech.fe_transform), got "
                         f"{type(fe_transform).__name__}")
    return fe_transform


def fem_registration(fixed, moving, fe_transform, *, interpolator: str = "linear") -> RegistrationResult:
    """The FE transform alone: warp ``moving`` onto ``fixed``'s grid with it.

    Parameters
    ----------
    fixed, moving : itk.Image
    fe_transform : itk.Transform or FEDisplacementField
        Maps fixed (deformed-space) points to moving (source) points: the FE
        pull-back field.
    interpolator : str
        As in :func:`itkbiomech.warp.warp_image` (linear, like elastix here).
    """
    t = _check_transform(fe_transform)
    t0 = time.perf_counter()
    warped = warp_image(_float_image(moving, "moving"), t, reference_image=_float_image(fixed, "fixed"),
                        interpolator=interpolator)
    return RegistrationResult(transform=t, warped=warped, method="fem", wall_s=time.perf_counter() - t0)


def hybrid_registration(fixed, moving, fe_transform, *, stages=("bspline_ffd",), overrides=None,
                        fixed_mask=None, moving_mask=None, number_of_threads=None, log_to_console=False,
                        output_directory=None) -> RegistrationResult:
    """FEM+FFD: the FE transform as elastix's external initial transform, refined by the FFD.

    Parameters are those of :func:`ffd_registration`, plus ``fe_transform``
    (as in :func:`fem_registration`). The returned transform is one
    ``itk.CompositeTransform``: FE field first, then the B-spline, exactly
    what elastix resampled with.
    """
    t = _check_transform(fe_transform)
    po = parameter_object(stages, overrides)
    return _run_elastix(fixed, moving, po, method="fem+ffd", external=t, fixed_mask=fixed_mask,
                        moving_mask=moving_mask, number_of_threads=number_of_threads,
                        log_to_console=log_to_console, output_directory=output_directory)
