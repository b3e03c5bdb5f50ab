"""The registration ladder on a study folder: every method on every target, its files, measures and comparisons.

:func:`register_study` checks everything it was given before any work (the
methods, the models, a diagnosis folder that must belong to the study,
targets that must have images, truth fields that must exist), then for each
target:

1. solves each FE model (the study's recorded model, ``"baseline"``, and/or
   the model a diagnosis extended it to, ``"diagnosed"``) and turns the
   solution into the pull-back displacement field on the target grid
   (:func:`~itkbiomech.transform.fe_displacement_field`, extended outside
   the body by the nearest body voxel so that the background moves with
   the body);
2. runs the methods: ``fem`` (that field alone), ``ffd`` (elastix alone:
   rigid, affine, then the 40 -> 20 -> 10 mm B-spline FFD, the thesis'
   chapter 5 set-up) and ``hybrid`` (the FE field as elastix's external
   initial transform, refined by the B-spline FFD);
3. measures each method the same way: block matching of the target (fixed)
   against the warped source (moving), inside the target's body and the
   warped source body; CENT / SMAD / DICE of each landmarked lesion
   (:func:`~itkbiomech.metrics.landmarks.inclusion_measures`); the Jacobian
   determinant of the transform and its folding count (voxels with
   det <= 0 inside the body); with a truth field, the distance between the
   method's and the true source point at every body voxel; everything also
   per region (the chest-wall layer, the skin layer, the interior);
4. compares the methods pairwise on the same blocks and lesions (paired
   t-test where the differences are normal by Shapiro-Wilk, Wilcoxon
   signed-rank otherwise), and FEM+FFD against FEM region by region
   (where the FFD made the FE result worse).

Files per target (``out/TARGET/``): ``METHOD_transform.h5`` (maps target
points to source points, ITK's resampling convention: ITK, SimpleITK, ANTs
and 3D Slicer read it), ``METHOD_field.nii.gz`` with ``METHOD_field_mask.nii.gz``
(the displacement in mm and the warped source body), ``METHOD_warped.nii.gz``
and ``METHOD_jacobian.nii.gz``. The results go to ``summary.json`` and the
report (:mod:`.report`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import shutil
import time
from pathlib import Path

import numpy as np
from scipy import ndimage, stats

from ..errors import InputError
from ..itk_adapters import image_from_array, image_grid, vector_array, vector_image_from_array
from ..metrics.blockmatching import block_matching, independent_blocks
from ..metrics.landmarks import inclusion_measures
from ..metrics.statistics import compare_models, describe
from ..model import (
    ModelSpec,
    baseline_spec,
    flat_planes,
    model_mesh,
    resolve_chest_wall,
    simulate,
    unloaded_warning,
    wall_signed_distance_mm,
)
from ..registration import ffd_registration, hybrid_registration
from ..results import strict_json
from ..studies.folder import Study, read_study
from ..studies.phantoms import truth_field_name
from ..transform import (
    fe_displacement_field,
    mask_path,
    read_displacement_field,
    write_displacement_field,
    write_transform,
)
from ..warp import jacobian_determinant_array, transform_to_field, warp_image, warp_labels, warp_mask

__all__ = ["METHODS", "MODELS", "REGIONS", "LadderSettings", "register_study", "method_name", "elastix_seconds"]

log = logging.getLogger(__name__)

#: The methods, as the command line names them; ``"fem+ffd"`` is accepted for ``"hybrid"``.
METHODS = ("fem", "ffd", "hybrid")
#: The FE models: the study's recorded one, and the one a diagnosis extended it to.
MODELS = ("baseline", "diagnosed")
#: The regions every measure is also reported in (a voxel or block belongs to the first that holds it).
REGIONS = ("chest_wall", "skin", "interior")
#: A change of the mean truth error (mm) that counts in a region's truth verdict (FEM+FFD against FEM).
TRUTH_MATERIAL_MM = 0.1
_ALIASES = {"fem+ffd": "hybrid", "fem": "fem", "ffd": "ffd", "hybrid": "hybrid"}


@dataclasses.dataclass(frozen=True)
class LadderSettings:
    """What :func:`register_study` runs.

    Attributes
    ----------
    methods : tuple of str
        Some of :data:`METHODS` (``"fem+ffd"`` is read as ``"hybrid"``).
    models : tuple of str
        The FE models of ``fem`` and ``hybrid``: some of :data:`MODELS`
        (``"diagnosed"`` needs a diagnosis folder).
    element_mm : float, optional
        Model element edge (mm); default the diagnosis' (so the diagnosed
        model is the one it measured), else 5 source voxels.
    block_mm : float, optional
        Block edge of the block matching (mm); default the diagnosis', else
        5 target voxels.
    ffd_stages, hybrid_stages : tuple of str
        elastix parameter files of the FFD alone (the thesis: rigid, affine,
        B-spline) and of the refinement after the FE model (B-spline only).
    ffd_iterations : int, optional
        ``MaximumNumberOfIterations`` of every elastix stage (default the
        parameter files': 300 for the B-spline).
    wall_layer_mm, skin_layer_mm : float
        Depth of the chest-wall region (the thesis' 8 mm rib layer) and of
        the skin region (mm).
    alpha : float
        Level of the assumption tests and of the region verdicts.
    """

    methods: tuple = METHODS
    models: tuple = ("baseline",)
    element_mm: float | None = None
    block_mm: float | None = None
    ffd_stages: tuple = ("rigid", "affine", "bspline_ffd")
    hybrid_stages: tuple = ("bspline_ffd",)
    ffd_iterations: int | None = None
    wall_layer_mm: float = 8.0
    skin_layer_mm: float = 5.0
    alpha: float = 0.05

    def __post_init__(self):
        methods = _names(self.methods, "methods", METHODS, aliases=_ALIASES)
        models = _names(self.models, "models", MODELS)
        if not methods:
            raise InputError(f"methods must name at least one of {list(METHODS)}")
        if set(methods) & {"fem", "hybrid"} and not models:
            raise InputError("the fem and hybrid methods need an FE model: models must name baseline and/or "
                             "diagnosed")
        object.__setattr__(self, "methods", methods)
        object.__setattr__(self, "models", models)
        for key in ("element_mm", "block_mm"):
            v = getattr(self, key)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"{key} must be a positive length in mm, got {v!r}")
        for key in ("wall_layer_mm", "skin_layer_mm"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"{key} must be a length of at least 0 mm, got {v!r}")
        it = self.ffd_iterations
        if it is not None and (isinstance(it, bool) or not isinstance(it, int) or it < 1):
            raise InputError(f"ffd_iterations must be a whole number of at least 1, got {it!r}")
        if not 0 < self.alpha < 1:
            raise InputError(f"alpha must lie between 0 and 1, got {self.alpha!r}")


def _names(values, what, allowed, aliases=None) -> tuple:
    if isinstance(values, str):
        values = [v for v in values.split(",") if v.strip()]
    out = []
    for v in values:
        key = (aliases or {}).get(str(v).strip(), str(v).strip())
        if key not in allowed:
            raise InputError(f"{what}: unknown name {v!r}; expected some of {list(allowed)}"
                             + (" (or fem+ffd for hybrid)" if aliases else ""))
        if key not in out:
            out.append(key)
    return tuple(out)


def method_name(method: str, model: str | None, n_models: int) -> str:
    """The name of one row of the ladder: ``ffd``, ``fem``, ``fem+ffd``, or with the model where several run."""
    base = {"fem": "fem", "ffd": "ffd", "hybrid": "fem+ffd"}[method]
    return base if model is None or n_models == 1 else f"{base} ({model})"


def _stem(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9+]+", "-", name).strip("-")


def elastix_seconds(log_text: str) -> float | None:
    """elastix's own time (s) from its log: every resolution's iterating plus the saving of the results."""
    res = [float(v) for v in re.findall(r"Time spent in resolution \d+ \(ITK initialization and iterating\): "
                                        r"([0-9.eE+-]+)", log_text)]
    saving = [float(v) for v in re.findall(r"Time spent on saving the results, applying the final transform "
                                           r"etc\.: ([0-9.eE+-]+) ms", log_text)]
    if not res:
        return None
    return float(sum(res) + 1e-3 * sum(saving))


# ---------------------------------------------------------------- inputs, checked before any work
def _read_diagnosis(folder, study: Study) -> dict:
    """A diagnosis' summary.json, refused unless it is complete and belongs to ``study``."""
    folder = Path(folder)
    path = folder / "summary.json"
    if not path.is_file():
        raise InputError(f"--diagnosis {folder}: no summary.json there; give the --out folder of "
                         "`itkbiomech diagnose` (or of `itkbiomech demo`: its diagnosis/ folder)")
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"--diagnosis {folder}: summary.json cannot be read ({exc})") from None
    if summary.get("status") != "complete":
        raise InputError(f"--diagnosis {folder}: the diagnosis did not complete (status "
                         f"{summary.get('status')!r}{', ' + summary['error'] if summary.get('error') else ''}); "
                         "its models are not final")
    root = summary.get("root")
    same_root = root is not None and Path(root).resolve() == Path(study.root).resolve()
    if summary.get("study") != study.name or not same_root:
        raise InputError(f"--diagnosis {folder} belongs to another study: it diagnosed {summary.get('study')!r} "
                         f"in {root}, not {study.name!r} in {study.root}")
    if not summary.get("models"):
        raise InputError(f"--diagnosis {folder}: summary.json records no models")
    return summary


def _model_specs(study: Study, s: LadderSettings, diagnosis) -> tuple:
    """``({model: (spec, description of where it comes from)}, element_mm, block_mm, warnings)``."""
    warnings, specs = [], {}
    summary = None
    if diagnosis is not None:
        summary = _read_diagnosis(diagnosis, study)
    if "diagnosed" in s.models and summary is None:
        raise InputError("the diagnosed model needs the diagnosis folder (--diagnosis DIR: the --out of "
                         "`itkbiomech diagnose` on this study)")
    needs_model = bool(set(s.methods) & {"fem", "hybrid"})
    if needs_model and "baseline" in s.models:
        specs["baseline"] = (baseline_spec(study), "the model the study records (study.toml)")
    if needs_model and "diagnosed" in s.models:
        final = summary["models"][-1]
        spec = ModelSpec.from_description(final["spec"])
        tissues = sorted(t.label for t in study.tissues)
        if sorted(k for k, _ in spec.c1) != tissues:
            raise InputError(f"--diagnosis {diagnosis}: its model has tissue labels {sorted(k for k, _ in spec.c1)}, "
                             f"the study {tissues}")
        claimed = [c["effect"] for c in summary.get("causes", []) if c.get("claimed")]
        specs["diagnosed"] = (spec, f"the final model of the diagnosis in {diagnosis} ({final['name']})")
        if not claimed:
            warnings.append(f"the diagnosis in {diagnosis} claimed no cause: its model is the recorded one")
    element_mm = s.element_mm or (summary["mesh"]["element_mm"] if summary else None)
    block_mm = s.block_mm or (summary.get("block_mm") if summary else None)
    return specs, element_mm, block_mm, warnings


def _check_targets(study: Study) -> None:
    missing = [t.name for t in study.targets if not t.image]
    if missing:
        raise InputError(f"study {study.name!r}: target(s) {missing} have no image; the registration ladder "
                         "registers 3-D images (an X-ray-only target has nothing to register)")


def _truth_files(study: Study, truth) -> dict:
    """``{target: field path}`` of a truth folder (a phantom's ``truth/``), every target's field present."""
    if truth is None:
        return {}
    folder = Path(truth)
    if not folder.is_dir():
        raise InputError(f"--truth {folder} is not a folder (a phantom's truth/ folder holds one field per target)")
    out = {}
    for t in study.targets:
        p = folder / truth_field_name(t.name)
        if not p.is_file() or not mask_path(p).is_file():
            raise InputError(f"--truth {folder}: no field {p.name} (with {mask_path(p).name}) for target {t.name!r}")
        out[t.name] = p
    return out


def _prepare_out(out, replace: bool) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"the output {out} is a file; give a folder for the registrations")
    if (out / "summary.json").exists():
        if not replace:
            raise InputError(f"{out} already holds a registration ladder (summary.json); choose another folder, "
                             "or replace it (--force, replace=True)")
        for p in out.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


# ---------------------------------------------------------------- the ladder
@dataclasses.dataclass
class _Target:
    """One target's images and its region map (voxel -> index into :data:`REGIONS`)."""

    name: str
    image: object
    mask: np.ndarray
    labels: object | None
    landmarks: dict
    regions: np.ndarray
    truth: np.ndarray | None
    truth_mask: np.ndarray | None
    mask_image: object = None

    def regions_at(self, points_mm) -> np.ndarray:
        """The region index (:data:`REGIONS`) of the voxel nearest each point (k, 3) mm."""
        grid = image_grid(self.image)
        idx = np.rint(grid.physical_to_index(np.asarray(points_mm, float).reshape(-1, 3))).astype(int)[:, ::-1]
        idx = np.clip(idx, 0, np.array(grid.shape) - 1)
        return self.regions[tuple(idx.T)]


def register_study(study, out, *, settings: LadderSettings = LadderSettings(), diagnosis=None, truth=None,
                   progress=None, replace: bool = False) -> dict:
    """Register a study's source to each target by FEM, FFD and FEM+FFD; write the files, summary and report.

    Parameters
    ----------
    study : Study or path
        A study folder (read and validated here).
    out : path
        Output folder; one sub-folder of files per target, ``summary.json``,
        ``report.md`` and figures.
    settings : LadderSettings
    diagnosis : path, optional
        The folder of a diagnosis of this study (``itkbiomech diagnose
        --out``): its final model is the ``"diagnosed"`` one.
    truth : path, optional
        A folder with each target's exact pull-back field
        (:func:`~itkbiomech.studies.phantoms.truth_field_name`: a digital
        phantom's ``truth/``); each method is then also measured against it.
    progress : callable(str), optional
        Receives one line per stage.
    replace : bool
        Replace a previous ladder in ``out`` (refused otherwise).

    Returns
    -------
    dict
        The summary (also in ``out/summary.json``).
    """
    t_start = time.perf_counter()
    say = progress or log.info
    if not isinstance(settings, LadderSettings):
        raise InputError(f"settings must be a LadderSettings, got {type(settings).__name__}")
    s = settings
    if not isinstance(study, Study):
        study = read_study(study)
    study.validate()
    study = resolve_chest_wall(study)
    _check_targets(study)
    specs, element_mm, block_mm, warnings = _model_specs(study, s, diagnosis)
    truth_paths = _truth_files(study, truth)
    out = _prepare_out(out, replace)


    source = _source(study)
    g = image_grid(source.labels)
    element_mm = element_mm or 5.0 * float(np.min(g.spacing))
    mesh = model_mesh(source.label_array, g, element_mm, study.chest_wall,
                      planes=flat_planes(study)) if specs else None
    say(f"study {study.name!r}: " + (f"model mesh {mesh.n_elements} hexahedra ({element_mm:g} mm, "
                                      f"{3 * mesh.n_nodes} DOFs); models {', '.join(specs)}; " if mesh else "")
        + f"methods {', '.join(s.methods)}")
    overrides = {"MaximumNumberOfIterations": s.ffd_iterations} if s.ffd_iterations else None
    targets, per_target = [], []
    done = []                   # the rows measured so far: a failure later writes them to summary.json
    try:
        for scan in study.targets:
            td = _target(study, scan, truth_paths.get(scan.name), s)
            targets.append(td)
            per_target.append(_ladder_of_target(study, scan, td, block_mm, specs, mesh, s, overrides, source,
                                                out, warnings, done, say))
    except BaseException as exc:
        partial = {"study": study.name, "root": str(study.root), "status": "failed",
                   "error": f"{type(exc).__name__}: {exc}", "seconds": round(time.perf_counter() - t_start, 1),
                   "rows": [_public(r) for r in done], "warnings": warnings}
        try:
            (out / "summary.json").write_text(strict_json(partial, indent=2))
            say(f"registration ladder failed ({type(exc).__name__}); what was measured is in {out / 'summary.json'}")
        except Exception as write_exc:  # never mask the original error
            log.error("could not write the partial summary: %s", write_exc)
        raise

    summary = {
        "study": study.name, "root": str(study.root), "status": "complete",
        "seconds": round(time.perf_counter() - t_start, 1),
        "methods": list(s.methods),
        "models": {k: {"spec": spec.describe(), "source": src} for k, (spec, src) in specs.items()},
        "diagnosis": str(diagnosis) if diagnosis is not None else None,
        "truth": str(truth) if truth is not None else None,
        "mesh": None if mesh is None else {"element_mm": element_mm, "elements": int(mesh.n_elements),
                                           "dofs": int(3 * mesh.n_nodes)},
        "settings": {"ffd_stages": list(s.ffd_stages), "hybrid_stages": list(s.hybrid_stages),
                     "ffd_iterations": s.ffd_iterations, "wall_layer_mm": s.wall_layer_mm,
                     "skin_layer_mm": s.skin_layer_mm, "alpha": s.alpha},
        "targets": [{**t, "rows": [_public(r) for r in t["rows"]], "hybrid_vs_fem": [_public(h) for h in
                                                                               t["hybrid_vs_fem"]]}
                    for t in per_target],
        "table": _table(per_target),
        "tissues": {str(t.label): t.name for t in study.tissues},
        "warnings": warnings,
    }
    (out / "summary.json").write_text(strict_json(summary, indent=2))
    from .report import write_ladder_report

    summary["figures"] = write_ladder_report(summary, per_target, targets, out)
    (out / "summary.json").write_text(strict_json(summary, indent=2))
    say(f"registration ladder written to {out} in {summary['seconds']:.0f} s")
    return summary


def _ladder_of_target(study, scan, td, block_mm, specs, mesh, s, overrides, source, out, warnings, done,
                      say) -> dict:
    """Every method on one target: the FE solves, the registrations, their measures and comparisons."""
    bmm = block_mm or 5.0 * float(np.min(image_grid(td.image).spacing))
    folder = out / scan.name
    folder.mkdir(exist_ok=True)
    rows, fe = [], {}
    for model, (spec, _) in specs.items():
        t0 = time.perf_counter()
        details = {}
        x = simulate(mesh, spec, study, scan, details=details)
        wall = time.perf_counter() - t0
        warnings.extend(_solve_warnings(scan.name, model, details))
        fe[model] = (fe_displacement_field(mesh, x, image_grid(td.image), outside="nearest"), wall)
        say(f"target {scan.name!r}: {model} model solved in {wall:.1f} s")
    for method in ("fem", "ffd", "hybrid"):
        if method not in s.methods:
            continue
        for model in (specs if method != "ffd" else [None]):
            name = method_name(method, model, len(specs))
            t0 = time.perf_counter()
            row = _run_method(method, model, name, source, td, fe, s, overrides)
            row.update(target=scan.name, model=model,
                       model_solve_s=None if model is None else round(fe[model][1], 2))
            _measure(row, td, bmm, folder)
            rows.append(row)
            done.append(row)
            bm = row["block_matching"]
            said = "no block matched" if not bm["n"] else \
                f"block matching {bm['mean_mm']:.2f} +- {bm['se_mm']:.2f} mm (n = {bm['n']})"
            say(f"target {scan.name!r}: {name}: {said}, {row['folding']['voxels']} folded voxels"
                + (f", {row['truth']['mean_mm']:.2f} mm from the truth" if row.get("truth") else "")
                + f" ({time.perf_counter() - t0:.1f} s)")
            warnings.extend(row.pop("_warnings", []))
    return {"target": scan.name, "block_mm": bmm, "rows": rows, "comparisons": _comparisons(rows, s.alpha),
            "hybrid_vs_fem": _hybrid_vs_fem(rows, td, s.alpha)}


@dataclasses.dataclass(frozen=True)
class _Source:
    """The source scan: its image (float), labels, their array and the body mask image."""

    image: object
    labels: object
    label_array: np.ndarray
    body: object


def _source(study) -> _Source:
    import itk

    image = study.read_image(study.source.image)
    image = itk.cast_image_filter(image, ttype=(type(image), itk.Image[itk.F, 3]))
    labels = study.read_image(study.source.labels)
    arr = itk.array_from_image(labels)
    return _Source(image, labels, arr, image_from_array((arr > 0).astype(np.uint8), image_grid(labels)))


def _target(study, scan, truth_path, s: LadderSettings) -> _Target:
    import itk

    img, labels, mask = study.read_scan(scan)
    grid = image_grid(img)
    regions = _region_map(study, grid, mask, s)
    truth = truth_mask = None
    if truth_path is not None:
        field, _ = read_displacement_field(truth_path)
        if not image_grid(field).same_as(grid):
            raise InputError(f"--truth field {truth_path} does not lie on target {scan.name!r}'s image grid")
        truth = vector_array(field)
        truth_mask = itk.array_from_image(itk.imread(str(mask_path(truth_path)))) > 0
        if not (truth_mask & mask).any():
            raise InputError(f"--truth field {truth_path}: its body mask does not overlap target {scan.name!r}'s body")
    return _Target(scan.name, img, mask, labels, study.landmarks(scan), regions, truth, truth_mask,
                   image_from_array(mask.astype(np.uint8), grid))


def _region_map(study, grid, mask, s: LadderSettings) -> np.ndarray:
    """Voxel -> region index (:data:`REGIONS`): the chest-wall layer, then the skin layer, the rest interior."""
    depth = ndimage.distance_transform_edt(mask, sampling=grid.spacing[::-1])
    regions = np.full(mask.shape, 2, np.int8)
    regions[depth <= s.skin_layer_mm] = 1
    if study.chest_wall is not None:
        pts = grid.physical_points()
        wall = np.abs(wall_signed_distance_mm(study.chest_wall, pts.reshape(-1, 3))).reshape(mask.shape)
        regions[wall <= s.wall_layer_mm] = 0
    return regions


def _solve_warnings(target, model, details) -> list:
    out = []
    if details.get("negative_eigenvalues"):
        out.append(f"target {target!r}, {model} model: the FE equilibrium is unstable (its tangent has "
                   f"{details['negative_eigenvalues']} negative eigenvalue(s)); its transform is as fragile")
    w = unloaded_warning(details, f"the {model} model for target {target!r}")
    if w:
        out.append(w)
    return out


def _run_method(method, model, name, source: "_Source", td: _Target, fe, s, overrides) -> dict:
    """One method on one target: its transform, warped source and labels, body mask and displacement."""
    ref = td.image
    row = {"name": name, "method": {"hybrid": "fem+ffd"}.get(method, method), "_warnings": []}
    if method == "fem":
        field, _ = fe[model]
        transform, elastix = field.transform, None
        t0 = time.perf_counter()
        warped = warp_image(source.image, transform, reference_image=ref)
        body = field.mask
        wall = time.perf_counter() - t0
        disp = vector_array(field.field)
    else:
        if method == "ffd":
            r = ffd_registration(ref, source.image, stages=s.ffd_stages, overrides=overrides)
        else:
            r = hybrid_registration(ref, source.image, fe[model][0].transform, stages=s.hybrid_stages,
                                    overrides=overrides)
        transform, warped, wall, elastix = r.transform, r.warped, r.wall_s, elastix_seconds(r.log)
        body = warp_mask(source.body, transform, reference_image=ref)
        disp = transform_to_field(transform, ref)
        row["final_metric"] = r.final_metric
    labels = None
    if td.labels is not None:
        labels = warp_labels(source.labels, transform, reference_image=ref, mask=body)
    row.update(wall_s=round(wall, 2), elastix_s=None if elastix is None else round(elastix, 2),
               _transform=transform, _warped=warped, _body=body, _labels=labels, _disp=disp)
    return row


def _measure(row, td: _Target, block_mm, folder: Path) -> None:
    """Block matching, lesion measures, the Jacobian and folding, the truth error; the files of one row."""
    import itk

    grid = image_grid(td.image)
    f = block_matching(td.image, row["_warped"], fixed_mask=td.mask_image, moving_mask=row["_body"],
                       final_block_mm=block_mm)
    mags = f.magnitudes
    d = describe(mags) if len(mags) else {"mean": None, "se": None, "n": 0}
    if not len(mags):
        row["_warnings"].append(f"target {td.name!r}, {row['name']}: no block matched (the warped source and the "
                                "target share no textured block); its block-matching error is unknown")
    block_region = td.regions_at(f.centres[f.valid])
    row["block_matching"] = {"mean_mm": d["mean"], "se_mm": d["se"], "n": d["n"],
                             "regions": {r: _mean_se(mags[block_region == k]) for k, r in enumerate(REGIONS)}}
    row["_bm"] = f
    row["_block_region"] = block_region
    lm = inclusion_measures(row["_labels"], td.labels, td.landmarks) if (td.labels is not None and td.landmarks) \
        else []
    row["lesions"] = lm
    row["landmarks"] = {k: _mean_se([r[k] for r in lm]) for k in ("cent_mm", "smad_mm", "dice")} if lm else None
    jac = jacobian_determinant_array(row["_disp"], grid)
    # inside the target body and the method's own (warped) body: outside the FE body the field is only the
    # nearest body voxel's, an extension, not the model's prediction
    inside = td.mask & (itk.array_from_image(row["_body"]) > 0)
    folded = (jac <= 0) & inside
    row["folding"] = {"voxels": int(folded.sum()), "voxels_in_image": int((jac <= 0).sum()),
                      "min_det": float(jac[inside].min()) if inside.any() else None,
                      "regions": {r: int(folded[td.regions == k].sum()) for k, r in enumerate(REGIONS)}}
    if row["folding"]["voxels"]:
        row["_warnings"].append(f"target {td.name!r}, {row['name']}: the transform folds {row['folding']['voxels']} "
                                f"body voxels (Jacobian determinant <= 0, minimum {row['folding']['min_det']:.3g})")
    row["_jac"] = jac
    if td.truth is not None:
        err = np.linalg.norm(row["_disp"] - td.truth, axis=-1)
        m = td.truth_mask & td.mask
        e = err[m]
        row["truth"] = {"mean_mm": float(e.mean()), "median_mm": float(np.median(e)),
                        "p95_mm": float(np.percentile(e, 95)), "max_mm": float(e.max()), "n_voxels": int(e.size),
                        "regions": {r: _mean_se(err[m & (td.regions == k)]) for k, r in enumerate(REGIONS)}}
        row["_truth_error"] = np.where(m, err, np.nan)
    stem = _stem(row["name"])
    files = {"transform": f"{td.name}/{stem}_transform.h5", "field": f"{td.name}/{stem}_field.nii.gz",
             "warped": f"{td.name}/{stem}_warped.nii.gz", "jacobian": f"{td.name}/{stem}_jacobian.nii.gz"}
    root = folder.parent
    write_transform(row["_transform"], root / files["transform"])
    write_displacement_field(vector_image_from_array(row["_disp"], grid), root / files["field"])
    itk.imwrite(row["_body"], str(mask_path(root / files["field"])), compression=True)
    itk.imwrite(row["_warped"], str(root / files["warped"]), compression=True)
    itk.imwrite(image_from_array(jac.astype(np.float32), grid), str(root / files["jacobian"]), compression=True)
    files["field_mask"] = str(mask_path(Path(files["field"])))
    row["files"] = files


def _mean_se(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"mean": None, "se": None, "n": 0}
    return {"mean": float(x.mean()), "se": float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else None,
            "n": int(x.size)}


# ---------------------------------------------------------------- comparisons
def _common_blocks(rows) -> np.ndarray:
    """Independent blocks valid in every row (the rows share the target's block lattice)."""
    f0 = rows[0]["_bm"]
    ok = independent_blocks(f0.centres, f0.block_mm).copy()
    for r in rows:
        if not np.array_equal(r["_bm"].centres, f0.centres):
            raise InputError("the block lattices of two methods differ; the paired tests need the same target grid")
        ok &= r["_bm"].valid
    return ok


def _pair(a, b, alpha) -> dict:
    """Paired comparison of two matched samples: the test chosen by Shapiro-Wilk on the differences, and why."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 3:
        return {"n": int(a.size), "test": None, "why": "fewer than 3 pairs", "p": None}
    if np.allclose(a, b):
        return {"n": int(a.size), "mean_a": float(a.mean()), "mean_b": float(b.mean()), "test": None,
                "why": "identical samples", "p": 1.0}
    r = compare_models({"a": a, "b": b}, paired=True, alpha=alpha)
    return {"n": int(a.size), "mean_a": float(a.mean()), "mean_b": float(b.mean()), "test": r["test"],
            "why": r["why"], "p": float(r["p"])}


def _comparisons(rows, alpha) -> list:
    """Every pair of rows on the same independent blocks, and on the same lesions."""
    if len(rows) < 2:
        return []
    ok = _common_blocks(rows)
    mags = [np.linalg.norm(r["_bm"].vectors[ok], axis=1) for r in rows]
    out = []
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            c = {"a": rows[i]["name"], "b": rows[j]["name"], "block_matching": _pair(mags[i], mags[j], alpha)}
            la = {r["inclusion"]: r for r in rows[i]["lesions"]}
            lb = {r["inclusion"]: r for r in rows[j]["lesions"]}
            keys = sorted(set(la) & set(lb))
            c["lesions"] = {k: _pair([la[q][k] for q in keys], [lb[q][k] for q in keys], alpha)
                            for k in ("cent_mm", "smad_mm", "dice")} if keys else None
            out.append(c)
    return out


def _hybrid_vs_fem(rows, td: _Target, alpha) -> list:
    """Where FEM+FFD is worse than FEM: per region, the paired block errors, the folding, the truth error.

    A region's verdict is ``"no blocks"`` where it has none (the chest-wall
    layer of a study without a chest wall), ``"worse"`` where FEM+FFD's block errors are
    larger (one-sided paired t-test, p < alpha, on the region's independent
    blocks), ``"better"`` the other way, else ``"no difference"``; with a
    truth, the mean change of the voxels' truth error is reported beside it
    with its own verdict: ``"worse"`` where it exceeds
    :data:`TRUTH_MATERIAL_MM` and more than half the region's voxels are
    worse (``truth_worse_in``). Weakly textured tissue can hide from the
    images what the truth shows.
    """
    out = []
    by = {(r["method"], r["model"]): r for r in rows}
    for (method, model), hyb in by.items():
        fem = by.get(("fem", model))
        if method != "fem+ffd" or fem is None:
            continue
        fb, hb = fem["_bm"], hyb["_bm"]
        ok = fb.valid & hb.valid
        ind = independent_blocks(fb.centres, fb.block_mm)
        reg = td.regions_at(fb.centres)
        diff = np.linalg.norm(hb.vectors, axis=1) - np.linalg.norm(fb.vectors, axis=1)
        regions = {}
        for k, name in enumerate(REGIONS):
            sel = ok & ind & (reg == k)
            entry = {"blocks": int(sel.sum()),
                     "block_diff_mm": float(diff[sel].mean()) if sel.any() else None,
                     "p_worse": _one_sided(diff[sel]), "p_better": _one_sided(-diff[sel]),
                     "folded_voxels_fem": fem["folding"]["regions"][name],
                     "folded_voxels_hybrid": hyb["folding"]["regions"][name]}
            if td.truth is not None:
                m = td.truth_mask & td.mask & (td.regions == k)
                dt = (hyb["_truth_error"] - fem["_truth_error"])[m]
                entry.update(truth_diff_mm=float(dt.mean()) if dt.size else None,
                             truth_worse_fraction=float((dt > 0).mean()) if dt.size else None)
            # the verdict is the images' (independent blocks); the truth, where given, is reported beside it
            if entry["blocks"] == 0:
                entry["verdict"] = "no blocks"          # an empty region (a study with no chest wall)
            elif entry["p_worse"] is not None and entry["p_worse"] < alpha:
                entry["verdict"] = "worse"
            elif entry["p_better"] is not None and entry["p_better"] < alpha:
                entry["verdict"] = "better"
            else:
                entry["verdict"] = "no difference"
            if td.truth is not None and entry["truth_diff_mm"] is None:
                entry["truth_verdict"] = "no voxels"
            elif entry.get("truth_diff_mm") is not None:
                dm, fw = entry["truth_diff_mm"], entry["truth_worse_fraction"]
                entry["truth_verdict"] = ("worse" if dm > TRUTH_MATERIAL_MM and fw > 0.5 else
                                          "better" if dm < -TRUTH_MATERIAL_MM and fw < 0.5 else "no difference")
            regions[name] = entry
        out.append({"model": model, "fem": fem["name"], "hybrid": hyb["name"], "regions": regions,
                    "worse_in": [k for k, v in regions.items() if v["verdict"] == "worse"],
                    "truth_worse_in": [k for k, v in regions.items() if v.get("truth_verdict") == "worse"]
                    if td.truth is not None else None,
                    "_diff": diff, "_ok": ok})
    return out


def _one_sided(d) -> float | None:
    """p of the one-sided test mean(d) > 0 (t-test), None for fewer than 3 values."""
    d = np.asarray(d, float)
    if d.size < 3:
        return None
    if np.allclose(d, 0):
        return 1.0
    return float(stats.ttest_1samp(d, 0.0, alternative="greater").pvalue)


def _table(per_target) -> list:
    """The thesis-style table: one row per method, pooled over targets (block matching over all blocks)."""
    names = []
    for t in per_target:
        for r in t["rows"]:
            if r["name"] not in names:
                names.append(r["name"])
    out = []
    for name in names:
        rows = [r for t in per_target for r in t["rows"] if r["name"] == name]
        mags = np.concatenate([r["_bm"].magnitudes for r in rows])
        where = np.concatenate([r["_block_region"] for r in rows])
        lesions = [le for r in rows for le in r["lesions"]]
        entry = {"name": name, "block_matching": _mean_se(mags),
                 "block_matching_regions": {reg: _mean_se(mags[where == k]) for k, reg in enumerate(REGIONS)},
                 **{k: _mean_se([le[k] for le in lesions]) for k in ("cent_mm", "smad_mm", "dice")},
                 "folded_voxels": int(sum(r["folding"]["voxels"] for r in rows)),
                 "wall_s": float(sum(r["wall_s"] + (r["model_solve_s"] or 0.0) for r in rows)),
                 "elastix_s": None if rows[0]["elastix_s"] is None else float(sum(r["elastix_s"] for r in rows))}
        entry["by_label"] = {str(lab): {k: _mean_se([le[k] for le in lesions if le["label"] == lab])
                                        for k in ("cent_mm", "smad_mm", "dice")}
                             for lab in sorted({le["label"] for le in lesions})}
        if all(r.get("truth") for r in rows):
            w = np.array([r["truth"]["n_voxels"] for r in rows], float)
            entry["truth_mean_mm"] = float(np.sum(w * [r["truth"]["mean_mm"] for r in rows]) / w.sum())
        out.append(entry)
    return out


def _public(d):
    return {k: v for k, v in d.items() if not k.startswith("_")}
