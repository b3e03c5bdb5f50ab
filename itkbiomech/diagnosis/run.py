"""The self-diagnosing study: baseline, error field, ranked causes, extended model, measured gain.

:func:`diagnose` runs the whole chain on a study folder:

1. the baseline model exactly as the study records it, on a mesh of the
   source labels; forward solve of every target; warp; block matching
   against the target image; the noise floor (the target matched with a
   re-noised copy of itself);
2. the measured correspondences (:mod:`.evidence`) and the regional
   statistics of the baseline error;
3. every candidate extension fitted by bounded least squares, in parallel
   through Dask (:mod:`.candidates`); the candidates ranked by the error
   they remove, with a one-sided paired t-test on non-overlapping blocks;
   a cause is claimed only if p < ``alpha`` and the gain is material (at
   least ``min_gain_fraction`` of the current error, ``min_gain_mm``, and
   the discretisation floor: how far the current model's predictions move
   when the mesh is refined, re-measured for each rung, and the model-error
   floor: the error that the data show beyond every direction the round's
   candidates move the predictions in, :func:`model_error_floor`);
   a runner-up that removes nearly as much (and is not significantly worse)
   is reported as not separable from the top cause;
4. the top cause is added to the model and the remaining candidates are
   tried again on top of it, while the gain stays significant;
5. every model of this ladder is warped and block-matched again (the gain
   measured on images, not on the correspondences), with landmark (CENT,
   SMAD, DICE per inclusion) tables, the paired tests, and the NCC mesh
   convergence check of the thesis' appendix A.

The result is written as ``summary.json``, ``report.md``, ``report.html``
and figures by :func:`itkbiomech.report.write_report`.

Each stage is a function that returns a frozen record with ``to_json()``
(what it adds to ``summary.json``): :func:`_set_up` a :class:`Setup` (the
images, the model mesh, the recorded model), :func:`_solve_baseline` a
:class:`Baseline` (step 1-2), :func:`_climb_ladder` a :class:`Ladder`
(steps 3-4; one :func:`_screen_round` and one :func:`_claim` per rung) and
:func:`_measure_ladder` a :class:`Measurement` (step 5). A stage's results
join the partial summary as soon as it ends, so a failure later keeps them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
from scipy import stats

from ..errors import InputError, SolverError
from ..itk_adapters import image_grid
from ..mesh.locate import PointLocator
from ..metrics.landmarks import inclusion_measures
from ..metrics.similarity import ncc
from ..metrics.statistics import describe
from ..model import (
    baseline_spec,
    block_edge_mm,
    flat_planes,
    model_mesh,
    resolve_chest_wall,
    sensitivities_apply,
    simulate,
    supports_beyond_plates,
    unloaded_warning,
)
from ..report import write_report
from ..studies.folder import Study, check_image_file, read_study
from ..units import M_TO_MM
from .candidates import JACOBIANS, WALL_LAYER_MM, candidates_for, fit_candidate, screen_candidate, task_record
from .evidence import (
    TargetData,
    block_errors,
    independent_blocks,
    measure_correspondences,
    noise_floor,
    regional_statistics,
    warp_source,
)

__all__ = ["DiagnosisSettings", "Diagnosis", "diagnose", "Executor", "Setup", "Baseline", "Ladder", "Measurement"]

log = logging.getLogger(__name__)

#: Element edge of the refined mesh (discretisation floor and mesh check) relative to the model's.
FINE_FACTOR = 0.7


@dataclasses.dataclass(frozen=True)
class DiagnosisSettings:
    """Settings of :func:`diagnose`.

    Attributes
    ----------
    element_mm : float or None
        Model element edge (default 5 source voxels).
    block_mm : float or None
        Final block edge of the block matching (default 5 target voxels).
    alpha : float
        Significance level of a claimed cause.
    min_gain_fraction, min_gain_mm : float
        A claimed cause must remove at least this fraction of the current
        mean error and this many mm. The model's own discretisation error
        (about 1.2 mm with 10 mm elements against the phantoms' 7 mm truth)
        is partly absorbed by any free parameter: with 1500 blocks a 2 %
        change of C1 removing 0.15 mm of it is "significant" at p = 1e-170,
        so significance alone cannot be the rule.
    model_error_fraction : float
        A claimed cause must also remove at least this fraction of the
        model-error floor (:func:`model_error_floor`: the current error beyond
        every direction the round's candidates can move the predictions in,
        less the noise and discretisation floors); 0 leaves it out of the rule
        (it is still measured and reported).
    separable_fraction : float
        A runner-up removing at least this fraction of the top cause's gain,
        and not significantly worse, makes the pair "not separable".
    max_causes : int
        Rungs of the model ladder.
    fit_evaluations : int
        Objective evaluations of each least-squares fit (screening fits and
        the refinement of the leader). Three were too few: with a truth of
        C1 x0.46 the fit stopped at x0.67 after probing x0.33.
    mesh_check : bool
        Run the NCC mesh convergence check of the final model (one solve on
        a 0.7x finer mesh).
    jacobian : {"tangent", "finite-difference"}
        The fits' Jacobians: from the tangent of each evaluation's own FE
        solve (one back-substitution per parameter), where the model allows
        it (:func:`~itkbiomech.model.sensitivities_apply`), or from
        forward differences of FE re-solves (one per parameter; the method
        before the tangent's, kept for comparison: ``itkbiomech bench
        diagnosis``).
    screening : {"linearised", "fits"}
        ``"linearised"`` (with tangent Jacobians): every candidate is first
        evaluated once at its start (or sweep points) and its best gain
        predicted from the tangent there (the linearised model's optimum
        within the bounds, :attr:`~.candidates.CandidateFit.linearised`);
        only the candidates whose evaluated or predicted gain reaches half
        of the smaller of the claim threshold and the round's best are then
        fitted by least squares (the others keep their screened point and
        prediction in the record). ``"fits"``: every fitted candidate is
        fitted (the method before).
    """

    element_mm: float | None = None
    block_mm: float | None = None
    alpha: float = 0.01
    min_gain_fraction: float = 0.20
    min_gain_mm: float = 0.15
    model_error_fraction: float = 1.0
    separable_fraction: float = 0.8
    max_causes: int = 3
    fit_evaluations: int = 6
    mesh_check: bool = True
    jacobian: str = "tangent"
    screening: str = "linearised"

    def __post_init__(self):
        for key in ("element_mm", "block_mm"):
            v = getattr(self, key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                                  or not 0 < v <= 1000):
                raise InputError(f"DiagnosisSettings.{key} must be a length in mm above 0 and at most 1000, got {v!r}")
        for key in ("max_causes", "fit_evaluations"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"DiagnosisSettings.{key} must be a whole number of at least 1, got {v!r}")
        if not 0 < self.alpha < 1:
            raise InputError(f"DiagnosisSettings.alpha must lie between 0 and 1, got {self.alpha!r}")
        for key in ("min_gain_fraction", "separable_fraction", "model_error_fraction"):
            if not 0 <= getattr(self, key) <= 1:
                raise InputError(f"DiagnosisSettings.{key} must lie between 0 and 1, got {getattr(self, key)!r}")
        if self.screening not in ("linearised", "fits"):
            raise InputError(f"DiagnosisSettings.screening must be 'linearised' or 'fits', got {self.screening!r}")
        if self.jacobian not in JACOBIANS:
            raise InputError(f"DiagnosisSettings.jacobian must be one of {JACOBIANS}, got {self.jacobian!r}")
        if not self.min_gain_mm >= 0:
            raise InputError(f"DiagnosisSettings.min_gain_mm must be at least 0, got {self.min_gain_mm!r}")


class Executor:
    """Runs independent tasks: through a Dask cluster, or in this process (``scheduler="sync"``).

    ``scheduler`` is ``"local"`` (a :class:`distributed.LocalCluster` of
    ``n_workers`` single-threaded processes, started on first use),
    ``"sync"``, a scheduler address (``tcp://host:8786``) or a
    :class:`distributed.Client`.
    """

    def __init__(self, scheduler="local", *, n_workers: int = 2):
        self.scheduler = scheduler
        self.n_workers = int(n_workers)
        self._client = None
        self._cluster = None

    def _ensure(self):
        if self._client is not None or self.scheduler == "sync":
            return
        from distributed import Client, LocalCluster

        # the scheduler's and nannies' start-up chatter would drown the progress lines
        logging.getLogger("distributed").setLevel(logging.WARNING)
        if isinstance(self.scheduler, Client):
            self._client = self.scheduler
        elif self.scheduler == "local":
            # One thread per worker process: the FE kernels and PARDISO are
            # themselves threaded, and two solves per core only contend. Numba's
            # pool is limited in each task (_single_threaded), not by
            # NUMBA_NUM_THREADS: the nanny sets that after the worker process
            # has imported numba, and the first kernel compiled in a worker (a
            # fresh install's empty cache) then failed with "Cannot set
            # NUMBA_NUM_THREADS to a different value once the threads have been
            # launched".
            self._cluster = LocalCluster(n_workers=self.n_workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None,
                                         env={"MKL_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
            self._client = Client(self._cluster)
        else:
            self._client = Client(str(self.scheduler))

    @property
    def description(self) -> str:
        if self.scheduler == "sync":
            return "in process (sync)"
        self._ensure()
        return f"dask {self._client.scheduler.address} ({len(self._client.scheduler_info()['workers'])} workers)"

    def map(self, fn, items, *args, **kwargs):
        items = list(items)
        if self.scheduler == "sync":
            return [fn(it, *args, **kwargs) for it in items]
        self._ensure()
        # hash=False: unique keys per call. With content-hashed keys a second map of the same arguments
        # re-scattered a key the scheduler was releasing from the first (the futures went "lost
        # dependencies" when the linearised screening followed its probe tasks with the fits).
        scattered = [self._client.scatter(a, broadcast=True, hash=False) for a in args]
        task = functools.partial(_single_threaded, fn) if self.scheduler == "local" else fn
        futures = [self._client.submit(task, it, *scattered, pure=False, **kwargs) for it in items]
        return self._client.gather(futures)

    def close(self):
        # a Client passed in belongs to the caller; one made here (local or by address) is closed
        if self._client is not None and self._client is not self.scheduler:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None


def _single_threaded(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` with numba's parallel kernels on one thread (the mask is per thread)."""
    import numba

    numba.set_num_threads(1)
    return fn(*args, **kwargs)


@dataclasses.dataclass
class Diagnosis:
    """Everything :func:`diagnose` found (``summary`` is what summary.json holds)."""

    summary: dict
    out: Path
    figures: dict = dataclasses.field(default_factory=dict)

    @property
    def causes(self) -> list:
        return self.summary["causes"]

    @property
    def claimed(self) -> list:
        return [c["effect"] for c in self.summary["causes"] if c["claimed"]]


#: The files a diagnosis writes into its folder.
OUTPUT_FILES = ("summary.json", "report.md", "report.html", "*.png")


def _prepare_out(out: Path, study, replace: bool) -> Path:
    """The output folder, checked before any work: not a file, not the study folder, no previous diagnosis."""
    if out.exists() and not out.is_dir():
        raise InputError(f"the output {out} is a file; give a folder for the diagnosis")
    root = study.root.resolve()
    if out.resolve() == root or root in out.resolve().parents:
        raise InputError(f"the output {out} lies in the study folder {study.root}; write the diagnosis elsewhere")
    if (out / "summary.json").exists():
        if not replace:
            raise InputError(f"{out} already holds a diagnosis (summary.json); choose another folder, or replace it "
                             "(--force, replace=True)")
        for pattern in OUTPUT_FILES:
            for f in out.glob(pattern):
                f.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def _check_element_size(study, s: DiagnosisSettings) -> None:
    """Refuse an element or block edge that the source image cannot mesh: below a voxel, or a quarter of its extent."""
    if s.element_mm is None and s.block_mm is None:
        return
    dims, spacing = check_image_file(study.path(study.source.labels))       # the header only
    spacing = np.asarray(spacing, float)
    extent = float(np.min(np.asarray(dims) * spacing))
    for key, v in (("element_mm", s.element_mm), ("block_mm", s.block_mm)):
        if v is not None and not float(spacing.min()) <= v <= extent / 4:
            raise InputError(f"{key} = {v:g} mm does not fit the source image ({study.source.labels}: voxels "
                             f"{np.round(spacing, 3).tolist()} mm, extent {extent:g} mm): expected one voxel "
                             f"({spacing.min():g} mm) to a quarter of the extent ({extent / 4:g} mm)")


def _target_data(study, scan):
    img, labels, mask = study.read_scan(scan)
    return TargetData(scan.name, img, mask, labels, study.landmarks(scan))


def _one_sided_paired(before, after):
    """p of the one-sided paired t-test 'after < before' (nan for fewer than 3 pairs)."""
    if len(before) < 3:
        return float("nan")
    d = np.asarray(before) - np.asarray(after)
    if np.all(d == 0):
        return 1.0
    return float(stats.ttest_rel(before, after, alternative="greater").pvalue)


def _mags(res: dict, corr) -> np.ndarray:
    return np.concatenate([np.linalg.norm(res[c.target], axis=1) for c in corr])


def _indep(corr) -> np.ndarray:
    return np.concatenate([c.independent for c in corr])


def diagnose(study, out, *, settings: DiagnosisSettings = DiagnosisSettings(), scheduler="local",
             progress=None, n_workers: int = 2, replace: bool = False) -> Diagnosis:
    """Diagnose a study folder; writes ``out/summary.json``, ``out/report.md``, ``out/report.html``.

    Parameters
    ----------
    study : Study or path
        A study folder (read and validated here).
    out : path
        Output folder.
    settings : DiagnosisSettings
    scheduler : "local", "sync", address or distributed.Client
        Where the candidate fits run (see :class:`Executor`).
    progress : callable(str), optional
        Receives one line per stage.
    n_workers : int
        Workers of the local Dask cluster (at least 1).
    replace : bool
        An ``out`` that already holds a diagnosis (``summary.json``) is
        refused unless ``replace``: then the previous diagnosis' files are
        removed before this one starts, so the folder never mixes two runs.
    """
    t_start = time.perf_counter()
    say = progress or (lambda m: log.info(m))
    if isinstance(n_workers, bool) or not isinstance(n_workers, int) or n_workers < 1:
        raise InputError(f"n_workers must be a whole number of at least 1, got {n_workers!r}")
    if not isinstance(study, Study):
        study = read_study(study)
    study.validate()
    _check_element_size(study, settings)
    study = resolve_chest_wall(study)          # worker processes need the surface file's full path
    out = _prepare_out(Path(out), study, replace)
    # What is known so far; written to summary.json if a later stage fails,
    # so that an error (or an interrupt) in round 3 does not lose rounds 1-2.
    partial = {"study": study.name, "root": str(study.root), "status": "running"}
    try:
        return _diagnose(study, out, settings, scheduler, say, n_workers, partial, t_start)
    except BaseException as exc:
        partial.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                       seconds=round(time.perf_counter() - t_start, 1))
        path = out / "summary.json"
        try:
            path.write_text(json.dumps(_jsonable(partial), indent=2))
            say(f"diagnosis failed ({type(exc).__name__}: {exc}); what was computed is in {path}")
        except Exception as write_exc:  # never mask the original error
            log.error("could not write the partial summary %s: %s", path, write_exc)
        raise


@dataclasses.dataclass(frozen=True)
class Setup:
    """Stage 0, what the study gives before any solve: images, the model mesh, the targets, the recorded model.

    ``warnings`` is the one list every later stage appends its warnings to.
    """

    source: object
    source_labels: object
    grid: object
    element_mm: float
    mesh: object
    targets: list
    block_mm: float
    spec: object
    warnings: list

    def to_json(self) -> dict:
        return {"mesh": {"element_mm": self.element_mm, "elements": int(self.mesh.n_elements),
                         "dofs": int(3 * self.mesh.n_nodes)},
                "warnings": self.warnings}


@dataclasses.dataclass(frozen=True)
class Baseline:
    """Stage 1, the recorded model: its target positions, error fields, correspondences and floors."""

    positions: dict
    negative_eigenvalues: dict
    fields: dict
    correspondences: list
    noise: dict
    noise_floor_mm: float
    independent: np.ndarray
    residuals: dict
    checks: object
    discretisation: dict
    regional: dict
    #: The recorded plate forces against the baseline's (:func:`plate_force_record`).
    plate_forces: list = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return {"baseline_negative_eigenvalues": self.negative_eigenvalues, "noise_floor_mm": self.noise_floor_mm,
                "noise": self.noise, "baseline_block_matching": {k: f.summary() for k, f in self.fields.items()},
                "discretisation_floor": self.discretisation, "baseline_regional": self.regional,
                "plate_forces": self.plate_forces}


@dataclasses.dataclass(frozen=True)
class Ladder:
    """Stages 2-4, the model ladder: every round's ranked candidates, the causes, the models that joined.

    ``steps`` holds each model of the ladder (the baseline first) with its
    spec, target positions and correspondence residuals;
    ``floor_per_round_mm`` the discretisation floor re-measured for the
    model each later round extended.
    """

    steps: list
    rounds: list
    causes: list
    adopted: list
    floor_per_round_mm: dict

    def discretisation(self, baseline: Baseline) -> dict:
        """The baseline's discretisation floor with the later rounds' floors (``per_round_mm``)."""
        if not self.floor_per_round_mm:
            return baseline.discretisation
        return {**baseline.discretisation, "per_round_mm": dict(self.floor_per_round_mm)}

    def to_json(self, baseline: Baseline) -> dict:
        # the live lists: the partial summary grows with them, round by round
        return {"discretisation_floor": self.discretisation(baseline), "rounds": self.rounds, "causes": self.causes}


@dataclasses.dataclass(frozen=True)
class Measurement:
    """Stage 5, the gain measured on images: every model of the ladder block-matched and landmarked again."""

    models: list
    gain: dict
    convergence: list | None

    def to_json(self) -> dict:
        return {"models": [_public(m) for m in self.models], "gain": self.gain,
                "mesh_convergence": self.convergence}


def _diagnose(study, out, s, scheduler, say, n_workers, partial, t_start):
    """The stages of :func:`diagnose`; records each stage's results in ``partial`` as it ends."""
    setup = _set_up(study, s, say, partial)
    base = _solve_baseline(study, setup, say, partial)
    partial.update(base.to_json())
    executor = Executor(scheduler, n_workers=n_workers)
    try:
        ladder = _climb_ladder(study, s, setup, base, executor, say, partial)
        measured = _measure_ladder(study, s, setup, base, ladder, say, partial)
    finally:
        executor.close()

    st, b, lad, m = setup.to_json(), base.to_json(), ladder.to_json(base), measured.to_json()
    summary = {
        "study": study.name, "root": str(study.root), "status": "complete",
        "seconds": round(time.perf_counter() - t_start, 1),
        "mesh": st["mesh"], "block_mm": setup.block_mm, "alpha": s.alpha,
        "noise_floor_mm": b["noise_floor_mm"], "noise": b["noise"],
        "discretisation_floor": lad["discretisation_floor"], "causes": lad["causes"], "models": m["models"],
        "gain": m["gain"], "rounds": lad["rounds"], "baseline_regional": b["baseline_regional"],
        "mesh_convergence": m["mesh_convergence"], "warnings": st["warnings"],
        "baseline_negative_eigenvalues": b["baseline_negative_eigenvalues"],
        "plate_forces": b["plate_forces"],
        "unexplained": _unexplained(s, base, ladder),
        "scheduler": str(scheduler) if not hasattr(scheduler, "scheduler") else "client",
    }
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    partial.clear()
    partial.update(summary, failed_stage="report")      # a failing report keeps the whole summary
    diag = Diagnosis(summary, out)

    diag.figures = write_report(diag, fields={"baseline": base.fields, "final": measured.models[-1]["_bm"]},
                                targets=setup.targets, mesh=setup.mesh, ladder=ladder.steps)
    say(f"diagnosis written to {out} in {summary['seconds']:.0f} s: "
        f"{diag.claimed or 'no cause claimed'}")
    return diag


def _set_up(study, s, say, partial) -> Setup:
    """Stage 0: the source and target images, the model mesh of the source labels, the recorded model."""
    import itk

    source = study.read_image(study.source.image)
    source = itk.cast_image_filter(source, ttype=(type(source), itk.Image[itk.F, 3]))
    src_labels = study.read_image(study.source.labels)
    g = image_grid(src_labels)
    element_mm = s.element_mm or 5.0 * float(np.min(g.spacing))
    mesh = model_mesh(itk.array_from_image(src_labels), g, element_mm, study.chest_wall,
                      planes=flat_planes(study))
    targets = [_target_data(study, t) for t in study.targets]
    block_mm = s.block_mm or 5.0 * float(np.min(image_grid(targets[0].image).spacing))
    spec0 = baseline_spec(study)
    partial["mesh"] = {"element_mm": element_mm, "elements": int(mesh.n_elements), "dofs": int(3 * mesh.n_nodes)}
    say(f"study {study.name!r}: model mesh {mesh.n_elements} hexahedra ({element_mm:g} mm, {3 * mesh.n_nodes} DOFs), "
        f"{len(targets)} target(s), blocks {block_mm:g} mm")
    warnings = []
    partial["warnings"] = warnings
    for b in supports_beyond_plates(mesh, spec0, study):
        warnings.append(f"the recorded set-up holds {b['nodes']} fixed chest-wall nodes up to "
                        f"{b['max_depth_mm']:.1f} mm beyond plate {b['plate']} of target {b['target']!r} at full "
                        "compression: with exact contact the set-up has no solution; the penalty contact leaves the "
                        "held nodes beyond the plate and shears the elements between them and the plate surface, so "
                        "the predictions near the wall's rim depend on the element size")
        say(f"warning: {warnings[-1]}")
    return Setup(source, src_labels, g, element_mm, mesh, targets, block_mm, spec0, warnings)


def _solve_baseline(study, setup: Setup, say, partial) -> Baseline:
    """Stage 1: the recorded model solved, its error fields, correspondences, noise and discretisation floors."""
    import itk

    mesh, spec0, warnings = setup.mesh, setup.spec, setup.warnings
    t0 = time.perf_counter()
    base_pos, negative, forces = {}, {}, []
    for t in setup.targets:
        details = {}
        base_pos[t.name] = simulate(mesh, spec0, study, study.target(t.name), details=details)
        negative[t.name] = details["negative_eigenvalues"]
        target = study.target(t.name)
        if any(getattr(p, "force_n", None) is not None for p in target.plates):
            # the force's response to C1: one more solve, at C1 x2 (plate_force_record)
            doubled = {}
            simulate(mesh, spec0.scaled_c1(2.0), study, target, details=doubled, check_stability=False)
            forces += plate_force_record(target, details.get("plate_forces_n") or [], doubled.get("plate_forces_n"))
        w = unloaded_warning(details, f"the baseline for target {t.name!r}")
        if w:
            warnings.append(w)
            say(f"warning: {w}")
    say(f"baseline model solved in {time.perf_counter() - t0:.1f} s")
    partial["baseline_negative_eigenvalues"] = negative
    for name, n_neg in negative.items():
        if n_neg:
            warnings.append(f"the baseline's equilibrium for target {name!r} is unstable: its tangent has {n_neg} "
                            "negative eigenvalue(s), a saddle point of the potential energy that a real body would "
                            "leave. Re-solves of the candidates near it may fail, or converge only with slow load "
                            "steps, and their predictions are as fragile as the baseline's")
            say(f"warning: {warnings[-1]}")
    corr, fields0, floors = [], {}, {}
    for td in setup.targets:
        warped, wmask = warp_source(mesh, base_pos[td.name], setup.source, td.image)
        f = block_errors(td, warped, wmask, block_mm=setup.block_mm)
        fields0[td.name] = f
        corr.append(measure_correspondences(mesh, base_pos[td.name], f, td, source_labels=setup.source_labels,
                                            chest_wall=study.chest_wall))
        floors[td.name] = noise_floor(td, block_mm=setup.block_mm)
        say(f"target {td.name!r}: baseline block-matching error {f.summary()['mean']:.2f} mm "
            f"(n = {f.summary()['n']}), noise floor {floors[td.name]['mean_mm']:.2f} mm")
    floor_mm = float(np.mean([v["mean_mm"] for v in floors.values()]))
    partial.update(noise_floor_mm=floor_mm, noise=floors,
                   baseline_block_matching={k: f.summary() for k, f in fields0.items()})
    t0 = time.perf_counter()
    checks = _ComparisonMeshes(itk.array_from_image(setup.source_labels), setup.grid, study.chest_wall,
                               setup.element_mm, flat_planes(study))
    res = {c.target: c.residuals(mesh, base_pos[c.target]) for c in corr}
    discretisation = _discretisation_floor(spec0, study, corr, res, checks, setup.element_mm, warnings)
    forces = _with_force_floor(forces, discretisation.pop("plate_forces_n", None))
    for f in forces:
        say(f"target {f['target']!r} plate {f['plate']}: measured force {f['measured_n']:.3g} N, the recorded model "
            f"{f['model_n']:.3g} N ({f['z']:+.1f} sd, with the model's own {f['discretisation_n']:.2g} N "
            "on the comparison mesh)")
        if abs(f["z"]) > FORCE_MISFIT_SD:
            warnings.append(f"the recorded model's force on plate {f['plate']} of target {f['target']!r} is "
                            f"{f['model_n']:.3g} N against {f['measured_n']:.3g} +- {f['sd_n']:.2g} N measured "
                            f"({f['z']:+.1f} sd, the model's discretisation {f['discretisation_n']:.2g} N included): "
                            f"the force alone asks for C1 x{f['c1_factor']:.3g}. Where plates prescribe the "
                            "deformation the images barely show the tissue's stiffness; the claims rest on the images")
    partial["plate_forces"] = forces
    if discretisation["mean_mm"] is None:
        say(f"discretisation floor: not measured, no comparison mesh converged ({time.perf_counter() - t0:.1f} s)")
    else:
        say(f"discretisation floor: the mesh {discretisation['comparison']} {setup.element_mm:g} -> "
            f"{discretisation['compared_element_mm']:g} mm moves the predicted correspondences by "
            f"{discretisation['mean_mm']:.2f} mm ({time.perf_counter() - t0:.1f} s)")
    regional = regional_statistics(corr, res, {c.target: np.linalg.norm(
        res[c.target] + c.target_mm - c.source_mm, axis=1) for c in corr})
    return Baseline(base_pos, negative, fields0, corr, floors, floor_mm, _indep(corr), res, checks,
                    discretisation, regional, forces)


def _climb_ladder(study, s, setup: Setup, base: Baseline, executor, say, partial) -> Ladder:
    """Stages 2-4: screen the candidates, claim the top one while the claim rule holds, extend, repeat.

    ``rounds`` and ``causes`` are in ``partial`` from the start and grow
    round by round, so a failure keeps the rounds that finished.
    """
    mesh = setup.mesh
    spec, pos, res = setup.spec, base.positions, base.residuals
    steps = [{"name": "baseline", "spec": setup.spec, "positions": base.positions, "residuals": base.residuals,
              "adds": None, "parameters": {}}]
    ladder = Ladder(steps, [], [], [], {})
    partial.update(ladder.to_json(base))
    f_scale = max(base.noise_floor_mm, 0.5)
    disc_mm = base.discretisation["mean_mm"] or 0.0
    for rung in range(s.max_causes):
        cands = [c for c in candidates_for(study, spec, mesh, ladder.adopted) if c.effect not in ladder.adopted]
        if not cands:
            break
        if rung > 0:
            disc_mm = _rung_floor(study, setup, base, ladder, spec, res, rung, say)
            partial["discretisation_floor"] = ladder.discretisation(base)
        ranked, rnd = _screen_round(study, s, setup, base, executor, cands, spec, pos, res, rung, disc_mm,
                                    f_scale, say)
        ladder.rounds.append(rnd)
        top = ranked[0]
        if not top["claimable"]:
            say(f"round {rung + 1}: no candidate removes a significant, material error "
                f"(best {top['effect']}: {top['gain_mm']:.2f} mm, p = {top['p_value']:.2g}); stopping")
            break
        _claim(s, base, ladder, ranked, rnd, say)
        fit = top["_fit"]
        for name, u in fit.unloaded.items():
            w = unloaded_warning(u, f"the model with {top['effect']} (round {rung + 1}) for target {name!r}")
            if w:
                setup.warnings.append(w)
                say(f"warning: {w}")
        spec, pos, res = fit.spec, fit.positions, fit.residuals
        steps.append({"name": " + ".join(["baseline"] + ladder.adopted), "spec": spec, "positions": pos,
                      "residuals": res, "adds": top["effect"], "parameters": top["parameters"]})
    # the unclaimed candidates of the last round, for the record
    if ladder.rounds:
        last = ladder.rounds[-1]
        for e in last["candidates"]:
            if e["effect"] not in ladder.adopted:
                absorbed, evidence = _absorbed(e, ladder.rounds, ladder.causes)
                ladder.causes.append({"effect": e["effect"],
                                      "evidence": evidence or _unclaimed_evidence(e, last["threshold_mm"], study,
                                                                                  base.plate_forces,
                                                                                  last.get("model_error_floor")),
                                      "p_value": e["p_value"], "gain_mm": e["gain_mm"],
                                      "parameters": e["parameters"], "uncertainty": e["uncertainty"],
                                      "round": last["round"], "claimed": False, "not_separable_from": [],
                                      "absorbed_by": absorbed, "reach": e.get("reach"),
                                      "visible": e.get("visible")})
                if absorbed:
                    say(f"{e['effect']}: {evidence}")
    return ladder


def _rung_floor(study, setup: Setup, base: Baseline, ladder: Ladder, spec, res, rung: int, say) -> float:
    """The discretisation floor of the model that a later round extends (mm): the larger of it and the baseline's.

    A tied wall that lets the body slide 27 mm moves the coarse mesh's
    error, and with the baseline's 0.28 mm floor a 2.9 deg plate yaw was
    claimed on top of it (no pose was hidden).
    """
    t0 = time.perf_counter()
    floor = _discretisation_floor(spec, study, base.correspondences, res, base.checks, setup.element_mm,
                                  setup.warnings)
    ladder.floor_per_round_mm[rung + 1] = floor["mean_mm"]
    said = "not measured" if floor["mean_mm"] is None else \
        f"{floor['mean_mm']:.2f} mm (mesh {floor['comparison']} to {floor['compared_element_mm']:g} mm)"
    say(f"round {rung + 1}: discretisation floor of the current model {said} ({time.perf_counter() - t0:.1f} s)")
    return max(base.discretisation["mean_mm"] or 0.0, floor["mean_mm"] or 0.0)


def _score(f, landscapes, cur, ind, near, corr) -> dict:
    """One candidate fit as a ranked entry: its gain over the current model, the paired test, its landscape."""
    entry = {"effect": f.effect, "description": f.candidate.description, "parameters": f.parameters,
             "n_solves": f.n_solves, "back_substitutions": f.back_substitutions, "jacobian": f.jacobian,
             "newton_iterations": f.newton_iterations,
             "seconds": round(f.seconds, 1),
             "landscape": landscapes.get(f.candidate, f.evaluations), "error": f.error,
             "uncertainty": f.uncertainty, "unloaded": f.unloaded or None}
    if f.error is None:
        m = _mags(f.residuals, corr)
        entry.update(mean_mm=float(m.mean()), gain_mm=float(cur.mean() - m.mean()),
                     p_value=_one_sided_paired(cur[ind], m[ind]), n=int(ind.sum()), _fit=f, _mags=m)
        if f.candidate.region == "chest_wall" and near.any():
            entry["region_gain_mm"] = float(cur[near].mean() - m[near].mean())
        if f.linearised is not None:
            entry["linearised_gain_mm"] = float(cur.mean() - _mags(f.linearised, corr).mean())
            entry["linearised_parameters"] = f.candidate.physical(f.linearised_theta)
    else:
        entry.update(mean_mm=None, gain_mm=float("-inf"), p_value=float("nan"), n=0)
    return entry


def _unexplained(s, base: Baseline, ladder: Ladder) -> dict:
    """What the final model of the ladder leaves unexplained: its mean correspondence error against the
    noise and discretisation floors combined (in quadrature), and where the rest lies.

    The discretisation floor is how far a finer (or coarser) mesh moves the predictions, not the model
    mesh's whole error, which is larger: ``mesh_error_mm`` extrapolates it for an error that falls with
    the square of the element edge (the floor's move over 1 - (h'/h)^2). ``verdict``: "explained" (the
    error exceeds the floors by at most ``min_gain_mm``), "mesh" (by more, but not more than the
    extrapolated mesh error: a finer model would tell) or "unexplained" (a model error that no
    candidate removed: a study made by another solver, with its own mesh, contact and unloading, left
    1.3-1.6 mm against floors of 0.4-0.9 mm). ``regional`` says where the error lies (by tissue label,
    near the chest wall, against the displacement).
    """
    final = ladder.steps[-1]
    res, corr = final["residuals"], base.correspondences
    mean = float(_mags(res, corr).mean())
    d = base.discretisation
    disc = d.get("mean_mm") or 0.0
    h, h2 = d.get("element_mm"), d.get("compared_element_mm")
    ratio = abs(1.0 - (h2 / h) ** 2) if h and h2 else 0.0
    mesh_error = disc / ratio if ratio > 0 else disc
    floor = float(np.hypot(base.noise_floor_mm, disc))
    verdict = ("explained" if mean - floor <= s.min_gain_mm else
               "mesh" if mean - float(np.hypot(base.noise_floor_mm, mesh_error)) <= s.min_gain_mm else "unexplained")
    regional = regional_statistics(corr, res, {c.target: np.linalg.norm(res[c.target] + c.target_mm - c.source_mm,
                                                                        axis=1) for c in corr})
    return {"model": final["name"], "mean_mm": mean, "floor_mm": floor, "excess_mm": mean - floor,
            "mesh_error_mm": float(mesh_error), "verdict": verdict, "explained": verdict == "explained",
            "regional": regional,
            # measured on the last round's current model: the final model when no cause was claimed there
            "model_error_floor": ladder.rounds[-1].get("model_error_floor") if ladder.rounds else None}


def plate_force_record(target, model_forces_n, doubled_forces_n=None) -> list:
    """The recorded plate forces of a target against a model's (``simulate``'s ``plate_forces_n``), N.

    One entry per plate with a measured ``force_n``: ``target``, ``plate``, ``measured_n``, ``sd_n``
    (the record's, or 5 % of it), ``model_n``, ``z`` (the misfit in standard deviations) and
    ``c1_factor``: the factor on every C1 that the force alone asks for. With ``doubled_forces_n``
    (the same model with every C1 doubled) the force is taken affine in the factor f,
    F(f) = F(1) + (f - 1) (F(2) - F(1)): exact in linear elasticity, where the plates' share of the
    force scales with C1 and gravity's does not (on the small compression twin, seed 3, the 10 mm model's
    top plate carries 7.76 N at the prior C1 and 18.03 N at twice it: gravity takes 2.5 N off, as the
    body sags away from the plate); without, the ratio of the forces.
    """
    out = []
    for i, (p, f) in enumerate(zip(target.plates, model_forces_n)):
        if getattr(p, "force_n", None) is None:
            continue
        sd = p.force_sd_n if p.force_sd_n is not None else 0.05 * p.force_n
        factor = float(p.force_n / f) if f > 0 else None
        if doubled_forces_n and doubled_forces_n[i] > f:
            factor = float(1.0 + (p.force_n - f) / (doubled_forces_n[i] - f))
        out.append({"target": target.name, "plate": i, "measured_n": float(p.force_n), "sd_n": float(sd),
                    "model_n": float(f), "z": float((f - p.force_n) / sd),
                    "doubled_c1_n": float(doubled_forces_n[i]) if doubled_forces_n else None,
                    "c1_factor": factor})
    return out


def _with_force_floor(forces, compared) -> list:
    """The plate-force records with the model's own discretisation error: ``discretisation_n``, how far the
    comparison mesh's force lies from the model's (``compared``: per target, ``simulate``'s
    ``plate_forces_n`` on that mesh; None where no comparison mesh solved), in quadrature with the
    record's ``sd_n`` in ``z``: a misfit that size is the mesh's, not the tissue's (on the small compression
    twin, seed 3, the 8 mm mesh's top-plate force lies 0.47 N, 6 %, from the 10 mm model's)."""
    out = []
    for f in forces:
        other = (compared or {}).get(f["target"])
        disc = abs(other[f["plate"]] - f["model_n"]) if other else 0.0
        sd = float(np.hypot(f["sd_n"], disc))
        out.append({**f, "discretisation_n": float(disc), "z": float((f["model_n"] - f["measured_n"]) / sd)})
    return out


def _reaches(fits, res) -> dict:
    """Per effect, how far its screened changes move the predicted correspondences (mm, mean over every block):
    each parameter's :attr:`~.candidates.CandidateFit.reach` (the largest over the effect's variants) and, for a
    probe point, the move it made from the current model (``res``: its residuals per target)."""
    out = {}
    for f in fits:
        if f.error is not None:
            continue
        r = out.setdefault(f.effect, {})
        for name, (label, mm) in f.reach.items():
            if name not in r or mm > r[name]["mm"]:
                r[name] = {"change": label, "mm": round(mm, 4)}
        if f.candidate.sweep is not None and f.residuals:
            moved = np.concatenate([np.linalg.norm(f.residuals[t] - res[t], axis=1) for t in res if t in f.residuals])
            params = f.parameters
            label = (", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in params.items())
                     if params else f.candidate.description)
            if "probe" not in r or moved.mean() > r["probe"]["mm"]:
                r["probe"] = {"change": label, "mm": round(float(moved.mean()), 4)}
    return out


def _gain_or_prediction(f, cur, corr) -> float:
    """The larger of a screened point's gain (mm) and the gain its tangent predicts; 0 for a failed point."""
    if f.error is not None:
        return 0.0
    g = float(cur.mean() - _mags(f.residuals, corr).mean())
    if f.linearised is not None:
        g = max(g, float(cur.mean() - _mags(f.linearised, corr).mean()))
    return g


def _screen_round(study, s, setup: Setup, base: Baseline, executor, cands, spec, pos, res, rung: int,
                  disc_mm: float, f_scale: float, say):
    """One round: every candidate screened in parallel, the leader refined by least squares, all ranked by gain.

    Returns the ranked entries (each with ``claimable``) and the round's
    record for ``summary.json``.
    """
    mesh, corr, ind = setup.mesh, base.correspondences, base.independent
    cur = _mags(res, corr)
    threshold = max(s.min_gain_mm, s.min_gain_fraction * float(cur.mean()), disc_mm)
    near = np.concatenate([c.wall_distance_mm for c in corr]) <= WALL_LAYER_MM
    linear = s.screening == "linearised" and s.jacobian == "tangent"
    fitted = [c for c in cands if c.sweep is None]
    # linearised screening: the fitted candidates whose tangent applies first evaluated at their start only;
    # without a tangent (frictional plates) a prediction is not to be had: fitted at once
    first = {c: linear and bool(c.names) and sensitivities_apply(c.apply(spec, c.x0), study.targets) is None for c in fitted}
    tasks = [(c, tuple(c.x0) if first[c] else None) for c in fitted] + \
        [(c, th) for c in cands if c.sweep is not None for th in c.sweep]
    say(f"round {rung + 1}: screening {len(cands)} candidate extensions ({len(tasks)} tasks) on "
        f"{executor.description}")
    t0 = t_round = time.perf_counter()
    kw = dict(f_scale=f_scale, max_nfev=s.fit_evaluations, resolution_mm=disc_mm, jacobian=s.jacobian)
    fits = executor.map(screen_candidate, tasks, spec, mesh, study, corr, pos, linearise=linear, **kw)
    records = [task_record(f, "fit" if th is None else "point") for f, (_, th) in zip(fits, tasks)]
    say(f"round {rung + 1}: {sum(f.n_solves for f in fits)} FE solves, {sum(f.back_substitutions for f in fits)} "
        f"back-substitutions in {time.perf_counter() - t0:.1f} s")
    if linear:
        best = {}
        for f in fits:
            best[f.effect] = max(best.get(f.effect, 0.0), _gain_or_prediction(f, cur, corr))
        top = max(best.values(), default=0.0)
        cut = 0.5 * min(threshold, top)
        # only the candidates screened at their start wait for a fit; one without a prediction is fitted
        promising = [c for c in fitted if first[c] and (best.get(c.effect, 0.0) >= cut or any(
            f.candidate == c and f.linearised is None for f in fits))]
        for c in fitted:
            if first[c] and c not in promising:
                say(f"round {rung + 1}: {c.effect} not fitted: at most {best[c.effect]:.2f} mm by its tangent "
                    f"(fits need {cut:.2f} mm)")
        if promising:
            t0 = time.perf_counter()
            more = executor.map(screen_candidate, [(c, None) for c in promising], spec, mesh, study, corr, pos, **kw)
            say(f"round {rung + 1}: fitted {', '.join(c.effect for c in promising)} ({sum(f.n_solves for f in more)} "
                f"FE solves, {time.perf_counter() - t0:.1f} s)")
            fits = list(fits) + list(more)
            records += [task_record(f, "fit") for f in more]
    work = list(fits)                   # every fit of the round, the refinement's too
    landscapes = {}
    for f in fits:
        landscapes.setdefault(f.candidate, []).extend(f.evaluations)
    scored, solves, backs, newton, predicted = {}, {}, {}, {}, {}
    for f in fits:
        entry = _score(f, landscapes, cur, ind, near, corr)
        solves[f.effect] = solves.get(f.effect, 0) + f.n_solves
        backs[f.effect] = backs.get(f.effect, 0) + f.back_substitutions
        newton[f.effect] = newton.get(f.effect, 0) + f.newton_iterations
        if entry.get("linearised_gain_mm") is not None:
            predicted[f.effect] = max(predicted.get(f.effect, -np.inf), entry["linearised_gain_mm"])
        # one entry per effect: the best of its sweep points and variants (the fibre axes)
        if f.effect not in scored or entry["gain_mm"] > scored[f.effect]["gain_mm"]:
            scored[f.effect] = entry
    reaches = _reaches(fits, res)
    for k, e in scored.items():
        e["n_solves"] = solves[k]
        e["back_substitutions"] = backs[k]
        e["newton_iterations"] = newton[k]
        e["linearised_gain_mm"] = predicted.get(k)
        e["reach"] = reaches.get(k) or None
    # refine the best screened point of the leading candidate by bounded least squares
    lead = max(scored.values(), key=lambda e: e["gain_mm"])
    if lead["error"] is None and lead["_fit"].candidate.names:
        t0 = time.perf_counter()
        f0 = lead["_fit"]
        ref = fit_candidate(f0.candidate, spec, mesh, study, corr, f0.positions, f_scale=f_scale,
                            x0=f0.theta, max_nfev=s.fit_evaluations, resolution_mm=disc_mm, jacobian=s.jacobian)
        work.append(ref)
        records.append(task_record(ref, "refinement"))
        if ref.error is None:
            e = _score(ref, landscapes, cur, ind, near, corr)
            e["linearised_gain_mm"] = lead.get("linearised_gain_mm")
            e["reach"] = lead.get("reach")
            e["landscape"] = lead["landscape"] + ref.evaluations
            e["n_solves"] = lead["n_solves"] + ref.n_solves
            e["back_substitutions"] = lead["back_substitutions"] + ref.back_substitutions
            e["newton_iterations"] = lead["newton_iterations"] + ref.newton_iterations
            if e["gain_mm"] >= lead["gain_mm"]:
                scored[lead["effect"]] = e
            elif not lead["uncertainty"]:
                # the screened point has no Jacobian; the refinement's, close by, is the estimate
                lead["uncertainty"] = ref.uncertainty
        say(f"round {rung + 1}: refined {lead['effect']} by least squares ({ref.n_solves} solves, "
            f"{ref.back_substitutions} back-substitutions, {ref.jacobian or 'no'} Jacobian, "
            f"{time.perf_counter() - t0:.1f} s)")
    ranked = sorted(scored.values(), key=lambda e: -e["gain_mm"])
    model_error = model_error_floor(res, work, corr, ind, base.noise_floor_mm, disc_mm)
    if model_error["mm"] is not None and s.model_error_fraction * model_error["mm"] > threshold:
        model_error["threshold_without_mm"] = threshold
        threshold = s.model_error_fraction * model_error["mm"]
        model_error["sets_threshold"] = True
    say(f"round {rung + 1}: model-error floor " + (
        f"{model_error['mm']:.2f} mm ({model_error['beyond_candidates_mm']:.2f} mm of the "
        f"{model_error['current_mm']:.2f} mm error lies beyond the {model_error['directions']} directions the "
        f"candidates move the predictions in); claim threshold {threshold:.2f} mm"
        if model_error["mm"] is not None else f"not measured ({model_error['why']})"))
    for e in ranked:
        e["claimable"] = bool(e["error"] is None and e["p_value"] < s.alpha and e["gain_mm"] >= threshold)
        e["visible"] = None if not e.get("reach") else bool(max(r["mm"] for r in e["reach"].values()) >= threshold)
    rnd = {"round": rung + 1, "current_mean_mm": float(cur.mean()), "threshold_mm": threshold,
           "model_error_floor": model_error,
           "fe_solves": int(sum(f.n_solves for f in work)),
           "back_substitutions": int(sum(f.back_substitutions for f in work)),
           "newton_iterations": int(sum(f.newton_iterations for f in work)),
           "seconds": round(time.perf_counter() - t_round, 2), "scheduler": executor.description,
           "tasks": records, "candidates": [_public(e) for e in ranked]}
    return ranked, rnd


def model_error_floor(res: dict, fits, corr, independent: np.ndarray, noise_mm: float, disc_mm: float) -> dict:
    """The model error that the data show beyond every candidate (mm): a floor of the claim rule.

    Each screened point and fit of a round moves the predicted correspondences
    by a field (its residuals less the current model's, ``res``); together
    they span the directions in which the round's candidates can change the
    predictions. The current residual on the independent blocks is split by
    least squares into its part in that span and the rest, which no candidate
    (nor any combination of them, to first order) can remove: error of the
    model that the candidates do not describe. ``mm`` is the rest's mean block
    length beyond the noise and discretisation floors (in quadrature, as for
    :func:`_unexplained`). A fitted parameter absorbs part of such an error
    wherever the error's pattern resembles its own (the reason for
    ``min_gain_fraction``); a gain under the error that no candidate explains
    is therefore not claimed as a cause. With a truth that shares no code with
    the model (the compression twin's quadratic-tetrahedron truth, seed 3, no
    hidden effect) the 10 mm model's blocks miss by 1.39 mm, of which 0.68 mm
    lies beyond the span of the round's 9 directions: a floor of 0.37 mm,
    under that case's 0.57 mm discretisation floor.

    Returns a dict: ``mm`` (None where not measured, with ``why``),
    ``current_mm`` (mean block error on the independent blocks),
    ``beyond_candidates_mm`` (the mean block length of the rest),
    ``directions`` (the independent move fields used), ``blocks``; the round
    adds ``sets_threshold`` and, where it does, ``threshold_without_mm``.
    """
    ind = np.asarray(independent, bool)
    r = np.concatenate([res[c.target] for c in corr])[ind]
    cols = []
    for f in fits:
        if f.error is not None or not f.residuals or any(c.target not in f.residuals for c in corr):
            continue
        d = (np.concatenate([f.residuals[c.target] for c in corr])[ind] - r).ravel()
        n = np.linalg.norm(d)
        if np.isfinite(n) and n > 1e-9 * max(1.0, np.linalg.norm(r)):
            cols.append(d / n)
    out = {"mm": None, "current_mm": float(np.linalg.norm(r, axis=1).mean()) if len(r) else None,
           "beyond_candidates_mm": None, "directions": 0, "blocks": int(len(r)),
           "noise_mm": float(noise_mm), "discretisation_mm": float(disc_mm), "sets_threshold": False}
    if len(r) < 10:
        return {**out, "why": f"{len(r)} independent blocks"}
    if not cols:
        return {**out, "why": "no candidate was evaluated"}
    D = np.stack(cols, axis=1)
    # an orthonormal basis of the span (rank-revealing: sweep points of one candidate are nearly parallel)
    u, sv, _ = np.linalg.svd(D, full_matrices=False)
    basis = u[:, sv > 1e-6 * sv[0]]
    flat = r.ravel()
    rest = (flat - basis @ (basis.T @ flat)).reshape(-1, 3)
    beyond = float(np.linalg.norm(rest, axis=1).mean())
    excess = float(np.sqrt(max(0.0, beyond ** 2 - noise_mm ** 2 - disc_mm ** 2)))
    return {**out, "mm": excess, "beyond_candidates_mm": beyond, "directions": int(basis.shape[1])}


def _claim(s, base: Baseline, ladder: Ladder, ranked: list, rnd: dict, say) -> None:
    """Claim the round's top entry: its evidence, the runners-up not separable from it, the C1 it re-estimates."""
    ind, rung, top = base.independent, rnd["round"] - 1, ranked[0]
    cur_mean = rnd["current_mean_mm"]
    ambiguous = []
    for e in ranked[1:]:
        if e["claimable"] and e["gain_mm"] >= s.separable_fraction * top["gain_mm"]:
            p_pair = _one_sided_paired(e["_mags"][ind], top["_mags"][ind])
            if not p_pair < s.alpha:
                ambiguous.append({"effect": e["effect"], "gain_mm": e["gain_mm"], "p_worse_than_top": p_pair})
    evidence = (f"extending the model with: {top['description']}, removes {top['gain_mm']:.2f} mm of the "
                f"{cur_mean:.2f} mm mean correspondence error (one-sided paired t-test on "
                f"{top['n']} non-overlapping blocks, p = {top['p_value']:.2g})")
    if top.get("region_gain_mm") is not None:
        evidence += (f"; estimated on the {WALL_LAYER_MM:g} mm chest-wall layer, where it removes "
                     f"{top['region_gain_mm']:.2f} mm")
    causes = ladder.causes
    causes.append({"effect": top["effect"], "evidence": evidence, "p_value": top["p_value"],
                   "gain_mm": top["gain_mm"], "parameters": top["parameters"],
                   "uncertainty": top["uncertainty"], "round": rung + 1,
                   "claimed": True, "not_separable_from": ambiguous})
    say(f"round {rung + 1}: cause {top['effect']} ({top['gain_mm']:.2f} mm, p = {top['p_value']:.2g}, "
        f"{top['parameters']})" + (f"; not separable from {[a['effect'] for a in ambiguous]}"
                                   if ambiguous else ""))
    if top["_fit"].candidate.rescale:
        # the C1 of the earlier global_stiffness cause, re-estimated in this joint fit
        r = top["parameters"]["c1_rescale"]
        for c in causes:
            if c["effect"] == "global_stiffness" and c["claimed"]:
                c["parameters"] = {**c["parameters"], "c1_factor": c["parameters"]["c1_factor"] * r}
                c["evidence"] += f"; C1 re-estimated x{r:.3g} in round {rung + 1}, with {top['effect']}"
                c["uncertainty"] = {}
    ladder.adopted.append(top["effect"])


def _measure_ladder(study, s, setup: Setup, base: Baseline, ladder: Ladder, say, partial) -> Measurement:
    """Stage 5: every model of the ladder warped and block-matched again, landmarks, the mesh check."""
    say("measuring every model of the ladder by block matching and landmarks")
    models = [_measure_model(step, setup.mesh, study, setup.source, setup.source_labels, setup.targets,
                             setup.block_mm) for step in ladder.steps]
    base_bm = models[0]["_bm"]
    for m in models[1:]:
        m["vs_baseline"] = _paired_blocks(base_bm, m["_bm"])
    final = models[-1]
    partial["models"] = [_public(m) for m in models]
    gain = {"baseline": models[0]["name"], "final": final["name"],
            "block_matching": final.get("vs_baseline"),
            "landmarks": _landmark_test(models[0], final) if len(models) > 1 else None}
    convergence = None
    if s.mesh_check:
        say("mesh convergence: the final model on a finer mesh (NCC of the warped images)")
        convergence = _mesh_convergence(ladder.steps[-1], study, setup.source, setup.targets, setup.mesh,
                                        base.checks, setup.element_mm, setup.warnings)
    return Measurement(models, gain, convergence)


class _ComparisonMeshes:
    """The meshes that the discretisation floor and the mesh check compare the model mesh with.

    First the refined mesh (``FINE_FACTOR`` times the model's element edge).
    Where a solve on it fails, a coarsened one (the edge divided by
    ``FINE_FACTOR``), built when first needed. A coarsening moves the
    predictions further than a refinement by the same factor (about twice,
    for an error that falls with the square of the element edge), so a floor
    measured on it errs on the side of claiming less.
    """

    def __init__(self, labels, grid, chest_wall, element_mm, planes=()):
        self._make = lambda mm: model_mesh(labels, grid, mm, chest_wall, planes=planes)
        h = float(np.min(grid.spacing))
        self._edges = {"refined": block_edge_mm(max(h, FINE_FACTOR * element_mm), grid),
                       "coarsened": block_edge_mm(element_mm / FINE_FACTOR, grid)}
        model_edge = block_edge_mm(element_mm, grid)
        self._meshes = {k: None for k, mm in self._edges.items() if mm != model_edge}

    def __iter__(self):
        """``(comparison, element_mm, make_mesh)``: the refined mesh first, then the coarsened one.

        ``make_mesh()`` builds the mesh on its first call (it may raise
        :class:`~itkbiomech.errors.InputError`: a rib surface that cuts
        the back elements of a coarse mesh).
        """
        for kind in list(self._meshes):
            yield kind, self._edges[kind], lambda kind=kind: self._mesh(kind)

    def _mesh(self, kind):
        if self._meshes[kind] is None:
            self._meshes[kind] = self._make(self._edges[kind])
        return self._meshes[kind]


def _discretisation_floor(spec, study, corr, residuals, checks, element_mm, warnings):
    """How far the model's predictions move on another mesh (mm, mean over correspondences).

    An error smaller than this is not attributable to the physics: any free
    parameter can trade with the discretisation error (with no hidden
    effect, a 5 deg plate yaw removed 0.49 mm of a 1.26 mm error of 10 mm
    elements against the phantom's 7 mm truth). A claimed cause must remove
    more than it.

    The refined mesh of ``checks`` is tried first, the coarsened one where
    its solve fails. Each failure is appended to ``warnings``; where no
    comparison mesh converges, ``mean_mm`` is None (the floor is not known)
    and the diagnosis goes on without it.
    """
    forces = {}

    def moved(kind, mm, other):
        loc = PointLocator(other, other.nodes * M_TO_MM)
        out = []
        for c in corr:
            details = {}
            x = simulate(other, spec, study, study.target(c.target), details=details, check_stability=False)
            if "plate_forces_n" in details:
                forces[c.target] = details["plate_forces_n"]
            elem, xi = loc.locate(c.source_mm)
            ok = elem >= 0
            pf = loc.interpolate(x * M_TO_MM, elem, xi)
            pc = residuals[c.target] + c.target_mm              # the model mesh's predictions
            out.append(np.linalg.norm(pf[ok] - pc[ok], axis=1))
        m = np.concatenate(out)
        return {"comparison": kind, "compared_element_mm": mm, "compared_dofs": int(3 * other.n_nodes),
                "mean_mm": float(m.mean()), "n": int(m.size), "plate_forces_n": dict(forces)}

    found, failed = _first_that_works(checks, "discretisation floor", warnings, moved)
    found = found or {"comparison": None, "compared_element_mm": None, "compared_dofs": None, "mean_mm": None,
                      "n": 0}
    return {"element_mm": element_mm, **found, "failed": failed}


def _first_that_works(checks, what, warnings, compare):
    """``compare(comparison, element_mm, mesh)`` on the first mesh of ``checks`` on which it succeeds.

    A mesh whose solve fails (SolverError) or that cannot be built
    (InputError) is noted in ``warnings`` and the next one is tried.
    Returns ``(result or None, failures)``.
    """
    failed = []
    for kind, mm, make in checks:
        try:
            return compare(kind, mm, make()), failed
        except (SolverError, InputError) as exc:
            failed.append({"comparison": kind, "compared_element_mm": mm, "error": str(exc)})
            warnings.append(f"{what}: the {kind} {mm:g} mm mesh failed ({exc})")
            log.warning(warnings[-1])
    return None, failed


def _absorbed(e, rounds, causes):
    """The claimed causes that took over an unclaimed candidate's gain, and the evidence, or ``([], None)``.

    A candidate that was claimable in an earlier round (significant and
    material) but no longer is after later causes joined the model
    explained part of the same error as they do. Where the hidden truth
    has both, the data cannot tell them apart at this resolution: a C1
    x2.24 left frictional plates (CT 234 kPa/m) -0.16 mm to gain on one
    AP compression, though friction alone had removed 1.61 mm.
    """
    if e.get("error"):
        return [], None
    first = next((r for r in rounds[:-1] for c in r["candidates"]
                  if c["effect"] == e["effect"] and c.get("claimable")), None)
    if first is None:
        return [], None
    before = next(c for c in first["candidates"] if c["effect"] == e["effect"])
    later = [c["effect"] for c in causes if c.get("claimed") and c["round"] >= first["round"]]
    text = (f"removed {before['gain_mm']:.2f} mm in round {first['round']} (p = {before['p_value']:.2g}, claimable) "
            f"but only {e['gain_mm']:.2f} mm once the model had {' and '.join(later)}: its earlier gain is explained "
            f"by {'that cause' if len(later) == 1 else 'those causes'}")
    return later, text


def _unclaimed_evidence(e, threshold_mm=None, study=None, forces=(), model_error=None):
    if e.get("error"):
        return f"the fit failed: {e['error']}"
    text = (f"removes {e['gain_mm']:.2f} mm (p = {e['p_value']:.2g}): below the claim rule "
            f"(p < alpha and a material gain)")
    # said only of the gains that the rest of the rule would have let through
    if model_error and model_error.get("sets_threshold") and threshold_mm is not None and \
            model_error.get("threshold_without_mm", 0.0) <= e["gain_mm"] < threshold_mm:
        text += (f"; the claim threshold {threshold_mm:.2f} mm is the model-error floor: "
                 f"{model_error['beyond_candidates_mm']:.2f} mm of the {model_error['current_mm']:.2f} mm error lies "
                 "beyond every direction the candidates move the predictions in, and a smaller gain may be a part "
                 "of that error absorbed by the fit")
    if e.get("visible") is False and threshold_mm is not None:
        text += "; " + cannot_be_seen(e["effect"], e["reach"], threshold_mm, study, forces)
    misfit = [f for f in forces if abs(f["z"]) > FORCE_MISFIT_SD]
    if e["effect"] in STIFFNESS_EFFECTS and misfit:
        f = max(misfit, key=lambda r: abs(r["z"]))
        text += (f"; the plate force disagrees with the model: target {f['target']!r} plate {f['plate']} measured "
                 f"{f['measured_n']:.3g} +- {f['sd_n']:.2g} N, the model {f['model_n']:.3g} N ({f['z']:+.1f} sd), "
                 f"which asks for C1 x{f['c1_factor']:.3g}")
    return text


#: A recorded plate force that the model misses by more than this many standard deviations is reported.
FORCE_MISFIT_SD = 3.0


#: Effects that change how stiff the body is: where plates prescribe the deformation, they act through gravity.
STIFFNESS_EFFECTS = ("global_stiffness", "inclusion_stiffness", "material_law", "anisotropy")


def cannot_be_seen(effect: str, reach: dict, threshold_mm: float, study=None, forces=()) -> str:
    """Why the images cannot show a candidate here: its largest reach (:func:`_reaches`) is under the claim
    threshold, and, where the set-up says why, the physics of it; with recorded plate forces
    (:func:`plate_force_record`), what they say of the stiffness."""
    name, r = max(reach.items(), key=lambda kv: kv[1]["mm"])
    text = (f"it cannot be seen here: {r['change']} moves the predicted correspondences by {r['mm']:.2f} mm on "
            f"average, under the {threshold_mm:.2f} mm claim threshold")
    if study is None:
        return text
    plated = all(t.plates for t in study.targets)
    if effect in STIFFNESS_EFFECTS and plated:
        text += (" (the plates prescribe the deformation, so the tissue's stiffness acts through gravity alone"
                 + (")" if forces else "; a measured plate force would show it)"))
    g_src = np.asarray(study.source.gravity, float)
    if effect == "unloaded_reference" and np.linalg.norm(g_src) > 0 and all(
            np.allclose(np.cross(g_src, t.gravity), 0.0) and g_src @ np.asarray(t.gravity, float) > 0
            for t in study.targets):
        text += (" (the source's gravity acts along the targets' own: the sag the unloaded state removes is in "
                 "every scan)")
    return text


def _public(d):
    return {k: v for k, v in d.items() if not k.startswith("_")}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def _measure_model(step, mesh, study, source, src_labels, targets, block_mm):
    """Block matching and per-inclusion landmarks of one model on every target."""
    bm, lm = {}, []
    for td in targets:
        warped, wmask = warp_source(mesh, step["positions"][td.name], source, td.image)
        f = block_errors(td, warped, wmask, block_mm=block_mm)
        bm[td.name] = f
        if td.labels is not None:
            wl, _ = warp_source(mesh, step["positions"][td.name], src_labels, td.image, labels=True)
            lm += _inclusion_measures(wl, td)
    mags = np.concatenate([f.magnitudes for f in bm.values()])
    d = describe(mags)
    out = {"name": step["name"], "adds": step["adds"], "parameters": step["parameters"],
           "spec": step["spec"].describe(),
           "block_matching": {"mean_mm": d["mean"], "se_mm": d["se"], "n": d["n"]},
           "landmarks": _landmark_summary(lm), "landmarks_per_inclusion": lm, "_bm": bm}
    return out


def _inclusion_measures(warped_labels, td):
    """CENT, SMAD, DICE of each landmarked inclusion of a target (see :func:`~itkbiomech.metrics.landmarks.inclusion_measures`)."""
    if not td.landmarks:
        return []
    return [{"target": td.name, **r} for r in inclusion_measures(warped_labels, td.labels, td.landmarks)]


def _landmark_summary(lm):
    if not lm:
        return None
    out = {}
    for k in ("cent_mm", "smad_mm", "dice"):
        d = describe([r[k] for r in lm])
        out[k] = {"mean": d["mean"], "se": d["se"], "n": d["n"]}
    return out


def _landmark_test(base, final):
    a = {(r["target"], r["inclusion"]): r for r in base["landmarks_per_inclusion"]}
    b = {(r["target"], r["inclusion"]): r for r in final["landmarks_per_inclusion"]}
    keys = sorted(set(a) & set(b))
    if len(keys) < 2:
        return None
    out = {}
    for k in ("cent_mm", "smad_mm", "dice"):
        x = np.array([a[q][k] for q in keys])
        y = np.array([b[q][k] for q in keys])
        r = stats.ttest_rel(x, y)
        out[k] = {"baseline": float(x.mean()), "final": float(y.mean()), "t": float(r.statistic),
                  "p": float(r.pvalue), "n": len(keys)}
    return out


def _paired_blocks(base: dict, model: dict) -> dict:
    """Paired test of block-matching error magnitudes on non-overlapping blocks valid in both."""
    xs, ys = [], []
    for name, fb in base.items():
        fm = model[name]
        if not np.array_equal(fb.centres, fm.centres):
            raise InputError("block lattices differ between models; the paired test needs the same target grid")
        ok = fb.valid & fm.valid & independent_blocks(fb.centres, fb.block_mm)
        xs.append(np.linalg.norm(fb.vectors[ok], axis=1))
        ys.append(np.linalg.norm(fm.vectors[ok], axis=1))
    x, y = np.concatenate(xs), np.concatenate(ys)
    r = stats.ttest_rel(x, y, alternative="greater")
    return {"test": "one-sided paired t-test on non-overlapping blocks valid in both models",
            "baseline_mean_mm": float(x.mean()), "model_mean_mm": float(y.mean()), "t": float(r.statistic),
            "p": float(r.pvalue), "n": int(x.size)}


def _mesh_convergence(final, study, source, targets, mesh, checks, element_mm, warnings):
    """Thesis appendix A: NCC between the source warped by the final model on its mesh and on another one.

    The refined mesh of ``checks`` first; the coarsened one where a solve on
    it fails (noted in ``warnings``). Returns None where neither converges.
    """
    import itk

    own = {td.name: itk.array_from_image(warp_source(mesh, final["positions"][td.name], source, td.image)[0])
           for td in targets}

    def compare(kind, mm, other):
        out = []
        for td in targets:
            x = simulate(other, final["spec"], study, study.target(td.name))
            b = itk.array_from_image(warp_source(other, x, source, td.image)[0])
            out.append({"target": td.name, "element_mm": element_mm, "comparison": kind,
                        "compared_element_mm": mm, "dofs": int(3 * mesh.n_nodes),
                        "compared_dofs": int(3 * other.n_nodes), "ncc": float(ncc(own[td.name][td.mask], b[td.mask]))})
        return out

    return _first_that_works(checks, "mesh convergence", warnings, compare)[0]
