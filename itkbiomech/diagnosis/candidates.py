"""Candidate model extensions, one per cause, each fitted by bounded least squares.

Each candidate names the effect it explains (the names of
:data:`~itkbiomech.studies.phantoms.EFFECTS`), the parameters it adds to a
:class:`~itkbiomech.model.ModelSpec`, their bounds, and the blocks its estimation
uses (the chest-wall candidate is estimated on the boundary layer only:
the thesis' staged estimation that separates CT from C1, figure 4.7). The
objective is the measured correspondences' residual ``phi(X) - c``
(:mod:`.evidence`), with a soft-L1 loss that stops a few false block
matches from steering the fit; :func:`scipy.optimize.least_squares` with
bounds does the fitting. Its Jacobian comes from the converged tangent
(``jacobian="tangent"``: :meth:`~itkbiomech.mechanics.sensitivity.Tangent.sensitivities`,
one back-substitution per parameter with the factors of the solve that
evaluated the residual, through the unloaded state where the model has one)
wherever no plate is frictional (:func:`~itkbiomech.model.sensitivities_apply`);
otherwise, and with ``jacobian="finite-difference"``, from forward
differences of FE re-solves that start from the nearest solution already
computed.

:func:`fit_candidate` is a plain function of picklable values, so a Dask
worker can run it.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import time

import numpy as np
from scipy import optimize

from ..errors import InputError, SolverError
from ..mesh.locate import interpolate_at
from ..model import SILICONE_OGDEN_ALPHA, plate_pose_axes, sensitivities_apply, simulate
from ..units import M_TO_MM

__all__ = ["Candidate", "CandidateFit", "candidates_for", "fit_candidate", "screen_candidate", "task_record",
           "WALL_LAYER_MM"]

log = logging.getLogger(__name__)

#: Boundary layer of the staged chest-wall estimation (the thesis used 8 and 14 mm rib masks).
WALL_LAYER_MM = 15.0


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One model extension: ``effect`` name, parameter names, start, bounds, Jacobian step."""

    effect: str
    names: tuple
    x0: tuple
    lower: tuple
    upper: tuple
    step: tuple
    region: str = "all"             # "all" or "chest_wall": the blocks the estimation uses
    options: tuple = ()             # extra fixed settings (e.g. the fibre axis)
    description: str = ""
    sweep: tuple | None = None      # screening points; None: screen by a least-squares fit
    warm: bool = False              # re-solves may start from the current solution (no contact change)
    rescale: bool = False           # the last parameter re-scales every C1 of the current model (joint fit)

    def apply(self, spec, theta):
        """The extended spec at parameters ``theta``."""
        t = np.asarray(theta, dtype=float)
        if self.rescale:
            spec, t = spec.scaled_c1(float(np.exp(t[-1]))), t[:-1]
        e = self.effect
        opts = dict(self.options)
        if e == "global_stiffness":
            return spec.scaled_c1(float(np.exp(t[0])))
        if e == "inclusion_stiffness":
            bulk = spec.c1_of(opts["bulk"])
            return spec.with_c1({int(n.split("_")[-1]): bulk * float(np.exp(v)) for n, v in zip(self.names, t)})
        if e == "plate_friction":
            return spec.with_friction(float(t[0]), float(10.0 ** t[1]))
        if e == "plate_pose":
            s = spec
            for target, axes in opts["plates"]:
                rot = np.zeros(3)
                for ax, name in zip(axes, self.names):
                    if name.startswith(target + ":"):
                        rot[ax] = t[self.names.index(name)]
                s = s.with_plate_rotation(target, 0, rot)
            return s
        if e == "chest_wall_sliding":
            return spec.with_tied_chest_wall(float(10.0 ** t[0]))
        if e == "unloaded_reference":
            return spec.with_unloading()
        if e == "anisotropy":
            return spec.with_fibre(np.eye(3)[opts["axis"]], float(np.exp(t[0])))
        if e == "material_law":
            return spec.with_material_law(float(t[0]))
        raise InputError(f"unknown candidate effect {e!r}")

    def physical(self, theta) -> dict:
        """Parameters in physical units for reports."""
        t = np.asarray(theta, dtype=float)
        if self.rescale:
            return {**self._physical(t[:-1]), "c1_rescale": float(np.exp(t[-1]))}
        return self._physical(t)

    def _physical(self, t) -> dict:
        e = self.effect
        if e == "global_stiffness":
            return {"c1_factor": float(np.exp(t[0]))}
        if e == "inclusion_stiffness":
            return {n.replace("log_c1_factor", "c1_factor"): float(np.exp(v)) for n, v in zip(self.names, t)}
        if e == "plate_friction":
            return {"mu": float(t[0]), "ct_pa_per_m": float(10 ** t[1])}
        if e == "plate_pose":
            return {f"{n} (deg)": float(v) for n, v in zip(self.names, t)}
        if e == "chest_wall_sliding":
            return {"ct_pa_per_m": float(10 ** t[0])}
        if e == "anisotropy":
            return {"fibre_axis": "xyz"[dict(self.options)["axis"]], "fibre_ratio": float(np.exp(t[0]))}
        if e == "material_law":
            return {"ogden_alpha": float(t[0])}
        return {}

    def uncertainty(self, theta, se, sensitivity, resolution_mm: float) -> dict:
        """Intervals of the physical parameters at ``theta``.

        The half-width of each is the larger of ``1.96 se`` (``se``: the
        statistical standard errors, which see only image noise) and
        ``resolution_mm / sensitivity``: the parameter change that moves
        the predicted correspondences by the model's own discretisation
        error (``sensitivity``: RMS prediction change, mm per unit
        parameter). Below that, the mesh's bias and the parameter cannot be
        told apart, however many blocks there are; with 1700 blocks the
        standard error alone gave mu of sticking plates +- 0.13, while mu
        0.6 and 1.0 move the model nodes by 0.02 mm. The interval is clipped
        to the bounds and mapped to physical units (each map is monotone in
        its parameter). A parameter is *identifiable* when the interval
        spans less than a quarter of its bounded range.
        """
        t = np.asarray(theta, float)
        se = np.asarray(se, float)
        sens = np.asarray(sensitivity, float)
        with np.errstate(divide="ignore"):
            half = np.maximum(1.96 * se, np.where(sens > 0, float(resolution_mm) / sens, np.inf))
        base = self.physical(t)
        out = {}
        for k, name in enumerate(self.names):
            # the physical quantity that moves with parameter k
            probe = t.copy()
            probe[k] += 1e-3
            moved = [q for q, v in self.physical(probe).items() if isinstance(v, float) and v != base[q]]
            if len(moved) != 1:
                continue
            lo_t, hi_t = t.copy(), t.copy()
            lo_t[k] = max(self.lower[k], t[k] - half[k])
            hi_t[k] = min(self.upper[k], t[k] + half[k])
            lo, hi = sorted((self.physical(lo_t)[moved[0]], self.physical(hi_t)[moved[0]]))
            out[moved[0]] = {"parameter": name, "se": float(se[k]), "sensitivity_mm": float(sens[k]),
                             "interval": [lo, hi],
                             "identifiable": bool(hi_t[k] - lo_t[k] < 0.25 * (self.upper[k] - self.lower[k]))}
        return out


def with_joint_c1(c: Candidate) -> Candidate:
    """``c`` with one more parameter: a factor on every C1 of the current model, fitted jointly.

    Staged estimation biases the stage fitted first: a homogeneous C1 fitted
    to a phantom with stiff inclusions absorbs them (x2.33 against the
    truth's bulk x2.07), and the inclusions fitted on top of that bulk then
    gain 0.15 mm only. Re-estimating the bulk with them undoes that.
    """
    return dataclasses.replace(c, names=c.names + ("log_c1_rescale",), x0=c.x0 + (0.0,),
                               lower=c.lower + (np.log(0.5),), upper=c.upper + (np.log(2.0),),
                               step=c.step + (0.1,), rescale=True,
                               # screening points start from the current C1 (a factor of 1)
                               sweep=None if c.sweep is None else tuple(tuple(p) + (0.0,) for p in c.sweep),
                               description=c.description + ", with every C1 re-estimated")


def candidates_for(study, spec, mesh, adopted=()) -> list:
    """The candidate extensions that make sense for a study and a current model.

    A candidate already in the model (frictional plates, a tied wall, the
    unloaded state, fibres) is not offered again; the plate candidates need
    plates, the chest-wall candidate a fixed chest wall. Once
    ``global_stiffness`` is among the ``adopted`` effects, the warm-startable
    candidates re-estimate C1 with their own parameters (:func:`with_joint_c1`).
    """
    out = _candidates(study, spec, mesh)
    if "global_stiffness" in adopted:
        out = [with_joint_c1(c) if c.warm and c.effect != "global_stiffness" else c for c in out]
    return out


def _candidates(study, spec, mesh) -> list:
    out = []
    out.append(Candidate("global_stiffness", ("log_c1_factor",), (0.0,), (np.log(0.2),), (np.log(5.0),), (0.1,),
                         description="scale C1 of every tissue", warm=True))
    known = {t.label for t in study.tissues if t.c1_pa is not None}
    carried = _labels_with_volume(mesh)
    unknown = [t.label for t in study.tissues if t.label not in known and t.label in carried]
    if unknown and known:
        bulk = next(t.label for t in study.tissues if t.c1_pa is not None)   # the first known tissue is the bulk
        names = tuple(f"log_c1_factor_{L}" for L in unknown)
        n = len(names)
        out.append(Candidate("inclusion_stiffness", names, (0.0,) * n, (np.log(0.05),) * n, (np.log(20.0),) * n,
                             (0.15,) * n, options=(("bulk", bulk),),
                             description="C1 per tissue label from the segmentation", warm=True))
    plated = [t for t in study.targets if t.plates]
    if plated and spec.plate_law == "frictionless":
        out.append(Candidate("plate_friction", ("mu", "log10_ct"), (0.8, 5.0), (0.0, 3.5), (1.5, 6.7), (0.15, 0.2),
                             description="Coulomb friction at the plates, mu and the stick stiffness CT",
                             sweep=((0.8, 5.5),)))
    if plated:
        names, plates = [], []
        for t in plated:
            ax = int(np.argmax(np.abs(t.plates[0].normal)))
            axes = tuple(a for a in range(3) if a != ax)
            names += [f"{t.name}:rot_{'xyz'[a]}" for a in axes]
            plates.append((t.name, axes))
        n = len(names)
        # screen by a yaw of the first target's first plate both ways, not about its hinge (the
        # refinement fits every axis)
        yaw = plates[0][1].index(plate_pose_axes(plated[0].plates[0])[0])
        pts = []
        for v in (-5.0, 5.0):
            th = [0.0] * n
            th[yaw] = v
            pts.append(tuple(th))
        out.append(Candidate("plate_pose", tuple(names), (0.0,) * n, (-12.0,) * n, (12.0,) * n, (1.0,) * n,
                             options=(("plates", tuple(plates)),),
                             description="rotation of each target's first (moving) plate", sweep=tuple(pts)))
    if study.chest_wall is not None and spec.chest_wall == "fixed":
        out.append(Candidate("chest_wall_sliding", ("log10_ct",), (5.0,), (3.0,), (7.5,), (0.2,), region="chest_wall",
                             description=f"tied chest wall, CT estimated on the {WALL_LAYER_MM:g} mm boundary layer",
                             sweep=((4.7,),)))
    if not spec.loaded and any(g != 0 for g in study.source.gravity):
        out.append(Candidate("unloaded_reference", (), (), (), (), (),
                             description="unloaded state under the source gravity before the target load",
                             sweep=((),)))
    if spec.ogden_alpha is None and spec.fibre is None:
        # the strain stiffening of a one-term Ogden law, screened by a fit from the exponent of the
        # measured silicone EF10_100T: at one compression level a stiffer law and a stiffer tissue are
        # nearly one model, so a fixed screening point loses to a fitted C1 (measured: 3.90 against
        # 3.94 mm on the small compression phantom, seed 1)
        out.append(Candidate("material_law", ("ogden_alpha",), (SILICONE_OGDEN_ALPHA,), (0.5,), (12.0,), (0.2,),
                             description="one-term Ogden law instead of neo-Hookean (exponent alpha; alpha = 2 is "
                                         "neo-Hookean), same small-strain C1", warm=True))
    if spec.fibre is None and spec.ogden_alpha is None and not spec.laws:
        for axis in range(3):
            out.append(Candidate("anisotropy", ("log_fibre_ratio",), (0.0,), (np.log(0.05),), (np.log(10.0),), (0.2,),
                                 options=(("axis", axis),),
                                 description=f"transversely isotropic, fibres along {'xyz'[axis]}",
                                 sweep=((np.log(3.0),),)))
    return out


def _labels_with_volume(mesh, min_elements: float = 0.5) -> set:
    """Tissue labels whose Gauss-point fractions add up to at least ``min_elements`` elements.

    A label with less weight cannot change the deformation measurably, and
    its C1 would be unidentifiable.
    """
    fr = mesh.tissue_fractions()
    w = fr.mean(axis=1).sum(axis=0)
    return {int(L) for L, v in zip(mesh.tissue_labels, w) if v >= min_elements}


@dataclasses.dataclass
class CandidateFit:
    """A fitted candidate: parameters, residuals per target, the FE solutions, the evaluations."""

    effect: str
    candidate: Candidate
    theta: np.ndarray
    spec: object
    residuals: dict
    positions: dict
    evaluations: list
    n_solves: int
    seconds: float
    error: str | None = None
    uncertainty: dict = dataclasses.field(default_factory=dict)
    #: Back-substitutions with a converged tangent (the Jacobian's columns, "tangent" Jacobians).
    back_substitutions: int = 0
    #: How the Jacobian was computed: "tangent", "finite-difference", or "" (no Jacobian needed).
    jacobian: str = ""
    #: Newton iterations of all the fit's target solves.
    newton_iterations: int = 0
    #: With ``linearise``: per target, the residuals (n, 3) mm that the linearised model predicts at
    #: ``linearised_theta`` (the robust least-squares optimum of the linear model within the bounds).
    linearised: dict | None = None
    linearised_theta: np.ndarray | None = None
    #: Where the fit ran: ``host:pid`` of the (worker) process.
    worker: str = ""
    #: Per target, where the model computes an unloaded state: its :data:`UNLOADED_KEYS` (as
    #: :func:`~itkbiomech.model.simulate` reports them) at the fitted parameters.
    unloaded: dict = dataclasses.field(default_factory=dict)
    #: With a tangent at ``theta``: per parameter, ``(step, mm)``: the mean distance (over every block of
    #: every target) that changing it by :func:`reach_step` moves the predicted correspondences,
    #: linearised. Under the claim threshold, the images cannot show the parameter at that size.
    reach: dict = dataclasses.field(default_factory=dict)

    @property
    def parameters(self) -> dict:
        return self.candidate.physical(self.theta)


#: How :func:`fit_candidate` may compute its Jacobian.
JACOBIANS = ("tangent", "finite-difference")

#: What :func:`~itkbiomech.model.simulate` reports of an unloaded state, kept per target with each fit.
UNLOADED_KEYS = ("unloaded_converged", "unloaded_max_error_mm", "unloaded_rms_error_mm")


def reach_step(name: str) -> tuple:
    """``(step, label)``: a change of parameter ``name`` that a study would call large, for the reach
    (:attr:`CandidateFit.reach`): a stiffness factor x2, mu 0.5, a stick stiffness x10, 5 deg of plate
    rotation, a fibre ratio x3, 2 on an Ogden exponent."""
    if "c1_factor" in name or "c1_rescale" in name:
        return float(np.log(2.0)), "C1 x2"
    if name == "mu":
        return 0.5, "mu +-0.5"
    if name == "log10_ct":
        return 1.0, "CT x10"
    if ":rot_" in name:
        return 5.0, f"{name.split(':')[0]} plate {name.split(':rot_')[1][0]}-rotation 5 deg"
    if name == "log_fibre_ratio":
        return float(np.log(3.0)), "fibre ratio x3"
    if name == "ogden_alpha":
        return 2.0, "Ogden alpha +-2"
    raise InputError(f"no reach step for parameter {name!r}")


def _reach(candidate, full) -> dict:
    """:attr:`CandidateFit.reach` from every block's derivatives ``full`` (per target, (n, 3, k), mm)."""
    J = np.concatenate([j for j in full], axis=0)                     # (n_blocks, 3, k)
    if not len(J):
        return {}
    mm = np.linalg.norm(J, axis=1).mean(axis=0)                       # mean |d x / d theta_k| (mm per unit)
    out = {}
    for k, name in enumerate(candidate.names):
        step, label = reach_step(name)
        out[name] = (label, float(mm[k] * step))
    return out


def _objective_rows(corr, region):
    if region == "chest_wall":
        return [c.wall_distance_mm <= WALL_LAYER_MM for c in corr]
    return [np.ones(len(c), bool) for c in corr]


def screen_candidate(task, spec, mesh, study, corr, warm: dict, *, f_scale: float = 1.0,
                     max_nfev: int = 6, resolution_mm: float = 0.0, jacobian: str = "tangent",
                     linearise: bool = False) -> CandidateFit:
    """One screening task: ``(candidate, theta)`` evaluates one sweep point; ``(candidate, None)`` fits.

    Sweep points of the candidates whose re-solves cannot start from the
    current solution (contact or boundary conditions change) each cost one
    FE solve with load steps; they run as separate tasks so that a cluster
    spreads them. ``linearise``: each evaluated point also predicts, from
    its tangent, the best the candidate can do near it
    (:attr:`CandidateFit.linearised`).
    """
    candidate, theta = task
    if theta is None:
        return fit_candidate(candidate, spec, mesh, study, corr, warm, f_scale=f_scale, max_nfev=max_nfev,
                             resolution_mm=resolution_mm, jacobian=jacobian)
    return fit_candidate(candidate, spec, mesh, study, corr, warm, f_scale=f_scale, x0=theta, max_nfev=0,
                         jacobian=jacobian, linearise=linearise)


def fit_candidate(candidate: Candidate, spec, mesh, study, corr, warm: dict, *, f_scale: float = 1.0,
                  max_nfev: int = 6, x0=None, resolution_mm: float = 0.0,
                  jacobian: str = "tangent", linearise: bool = False) -> CandidateFit:
    """Fit one candidate by bounded least squares; a failed FE solve is reported, not raised.

    Parameters
    ----------
    candidate : Candidate
    spec : ModelSpec
        The current model (the candidate extends it).
    mesh : Mesh
        Model mesh in the source configuration (m).
    study : Study
    corr : list of Correspondences
        One per target, the measured pairs.
    warm : dict
        Target name -> nodal target positions (m) of the current model.
    f_scale : float
        Soft-L1 scale (mm): residuals beyond it count linearly.
    max_nfev : int
        Objective evaluations allowed to :func:`scipy.optimize.least_squares`
        (each costs one FE solve per target, and each Jacobian one more per
        parameter); 0 evaluates ``x0`` only.
    x0 : array-like, optional
        Start (default the candidate's).
    resolution_mm : float
        The model's discretisation error (mm): parameter changes that move
        the predictions by less are reported as unresolved
        (:meth:`Candidate.uncertainty`).
    jacobian : {"tangent", "finite-difference"}
        ``"tangent"``: the Jacobian from the tangent of each evaluation's
        own solve, where :func:`~itkbiomech.model.sensitivities_apply`
        allows it (else finite differences); ``"finite-difference"``:
        forward differences of re-solves (one per parameter).
    linearise : bool
        With ``max_nfev=0`` and a tangent Jacobian: also predict, from the
        tangent at ``x0``, the residuals at the robust (soft-L1) optimum of
        the linearised model within the bounds, at the cost of one
        back-substitution per parameter and no FE solve
        (:attr:`CandidateFit.linearised`). The screening ranks the
        candidates by it, so that only the promising ones pay for full fits.
    """
    if jacobian not in JACOBIANS:
        raise InputError(f"jacobian must be one of {JACOBIANS}, got {jacobian!r}")
    t0 = time.perf_counter()
    targets = {t.name: t for t in study.targets}
    rows = _objective_rows(corr, candidate.region)
    cache = {}
    last = {"pos": dict(warm)}
    n_solves = [0]

    failed = set()
    worst = {}
    start = np.asarray(candidate.x0 if x0 is None else x0, float)
    analytic = bool(jacobian == "tangent" and candidate.names and (max_nfev > 0 or linearise)
                    and sensitivities_apply(candidate.apply(spec, start), study.targets) is None)
    # the residual's difference steps: a thousandth of the re-solves' steps (no solver noise to beat)
    res_steps = 1e-3 * np.asarray(candidate.step, float)
    tangent_jac, full_jac = {}, {}      # objective rows; every block of every target (n, 3, k)
    n_back, n_newton = [0], [0]

    def evaluate(theta):
        key = _key(theta)
        if key in cache:
            return cache[key]
        s = candidate.apply(spec, theta)
        pos, res, unl, cols = {}, {}, {}, []
        try:
            for c in corr:
                det = {}
                extra = {"sensitivity": (lambda th: candidate.apply(spec, th), np.asarray(theta, float),
                                         res_steps)} if analytic else {}
                x = simulate(mesh, s, study, targets[c.target],
                             warm=last["pos"].get(c.target) if candidate.warm else None, details=det,
                             check_stability=False, **extra)
                n_solves[0] += 1
                n_newton[0] += det.get("newton_iterations", 0)
                pos[c.target] = x
                res[c.target] = c.residuals(mesh, x)
                if analytic:
                    n_back[0] += det["back_substitutions"]
                    # the residuals interpolate the nodal positions linearly: their derivative is the
                    # interpolated nodal derivative
                    cols.append(np.stack([interpolate_at(mesh, d * M_TO_MM, c.element, c.xi)
                                          for d in det["sensitivities"]], axis=-1))        # (n, 3, k)
                if "unloaded_converged" in det:
                    unl[c.target] = {k: det[k] for k in UNLOADED_KEYS}
        except SolverError as exc:
            n_solves[0] += 1
            if "vec" not in worst:
                raise                       # the start itself has no solution: the fit fails
            # A trial point without equilibrium (a wall so loose the body
            # slides off) counts as a step that made things worse: twice the
            # worst residual seen, so least_squares shrinks its trust region
            # instead of the whole fit failing.
            log.info("candidate %s: no solution at %s (%s); step rejected", candidate.effect,
                     np.round(theta, 4).tolist(), exc)
            failed.add(key)
            cache[key] = (2.0 * worst["vec"], None, None, s, {})
            return cache[key]
        last["pos"] = pos
        if analytic:
            full_jac[key] = cols
            tangent_jac[key] = np.concatenate([j[r].reshape(-1, j.shape[-1]) for j, r in zip(cols, rows)], axis=0)
        vec = np.concatenate([res[c.target][r].ravel() for c, r in zip(corr, rows)])
        if "vec" not in worst or vec @ vec > worst["vec"] @ worst["vec"]:
            worst["vec"] = vec
        cache[key] = (vec, res, pos, s, unl)
        return cache[key]

    evaluations = []

    def fun(theta):
        vec = evaluate(theta)[0]
        key = _key(theta)
        evaluations.append({"theta": [float(v) for v in theta], "failed": key in failed,
                            "mean_error_mm": None if key in failed else
                            float(np.linalg.norm(vec.reshape(-1, 3), axis=1).mean())})
        return vec

    jacobians = {}

    def jac(theta):
        f0 = evaluate(theta)[0]
        if _key(theta) in tangent_jac:
            J = tangent_jac[_key(theta)]
            jacobians[_key(theta)] = J
            return J
        J = np.empty((f0.size, len(theta)))
        for k, h in enumerate(candidate.step):
            # step inward at an upper bound so the probe stays feasible, and
            # the other way where the first probe has no solution
            first = h if theta[k] + h <= candidate.upper[k] else -h
            for hk in (first, -first):
                th = np.array(theta, dtype=float)
                th[k] += hk
                if _key(th) not in failed:
                    f1 = evaluate(th)[0]
                    if _key(th) not in failed:
                        break
            else:
                raise SolverError(f"candidate {candidate.effect}: no solution on either side of "
                                  f"{np.round(theta, 4).tolist()} for the Jacobian of {candidate.names[k]}")
            J[:, k] = (f1 - f0) / hk
        jacobians[_key(theta)] = J
        return J

    try:
        unc = {}
        if not candidate.names or max_nfev == 0:
            theta = start
            fun(theta)
        else:
            # Solved for the change from the start: least_squares' first trust
            # radius is |x0 / x_scale|, so a start of log10 CT = 4.7 allowed a
            # first step of 4.7 decades (to a wall too loose to solve).
            lo, hi = np.asarray(candidate.lower) - start, np.asarray(candidate.upper) - start
            r = optimize.least_squares(lambda d: fun(start + d), np.zeros_like(start), jac=lambda d: jac(start + d),
                                       bounds=(lo, hi), loss="soft_l1", f_scale=float(f_scale),
                                       x_scale=np.asarray(candidate.step), max_nfev=int(max_nfev),
                                       xtol=1e-3, ftol=1e-3)
            theta = start + r.x
            # least_squares may stop at a point it never evaluated exactly as returned
            fun(theta)
            if _key(theta) in failed:
                raise SolverError(f"candidate {candidate.effect}: the fit ended at a point without a solution")
            # the raw (not loss-weighted) Jacobian nearest the solution gives the sensitivities
            if jacobians:
                near = min(jacobians, key=lambda k: float(np.linalg.norm(np.asarray(k) - theta)))
                sens = np.sqrt((jacobians[near] ** 2).sum(axis=0) / (jacobians[near].shape[0] / 3))
                unc = candidate.uncertainty(theta, _standard_errors(r, corr, rows), sens, resolution_mm)
        vec, res, pos, s, unl = evaluate(theta)
        lin, lin_theta, reach = None, None, {}
        if linearise and _key(theta) in full_jac:
            lin_theta, lin = _linearised_optimum(candidate, theta, vec, tangent_jac[_key(theta)], res,
                                                 full_jac[_key(theta)], f_scale)
        if _key(theta) in full_jac:
            reach = _reach(candidate, full_jac[_key(theta)])
        how = "" if not jacobians and lin is None else "tangent" if analytic else "finite-difference"
        return CandidateFit(candidate.effect, candidate, np.asarray(theta), s, res, pos, evaluations, n_solves[0],
                            time.perf_counter() - t0, uncertainty=unc, unloaded=unl, back_substitutions=n_back[0],
                            jacobian=how, newton_iterations=n_newton[0], linearised=lin, linearised_theta=lin_theta,
                            worker=_worker(), reach=reach)
    except (SolverError, InputError) as exc:
        log.warning("candidate %s failed: %s", candidate.effect, exc)
        return CandidateFit(candidate.effect, candidate, start, None, {}, {}, evaluations,
                            n_solves[0], time.perf_counter() - t0, error=str(exc), back_substitutions=n_back[0],
                            newton_iterations=n_newton[0], worker=_worker())


def _linearised_optimum(candidate, theta, vec, J, res, full, f_scale):
    """The linearised model's robust optimum within the bounds, and its predicted residuals per target.

    ``vec`` and ``J`` are the objective's rows (the candidate's region),
    ``res`` and ``full`` every block's residuals (n, 3) and derivatives
    (n, 3, k) per target.
    """
    t = np.asarray(theta, float)
    lo = np.asarray(candidate.lower, float) - t
    hi = np.asarray(candidate.upper, float) - t
    # soft-L1 like the fits, so that a few false matches do not steer the prediction either
    r = optimize.least_squares(lambda d: vec + J @ d, np.clip(np.zeros_like(t), lo, hi), jac=lambda d: J,
                               bounds=(lo, hi), loss="soft_l1", f_scale=float(f_scale),
                               x_scale=np.asarray(candidate.step, float))
    pred = {name: res[name] + full_j @ r.x for name, full_j in zip(res, full)}
    return t + r.x, pred


def _worker() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def task_record(fit: CandidateFit, kind: str) -> dict:
    """One task of a screening round for ``summary.json``: what ran where, for how long."""
    return {"effect": fit.effect, "kind": kind, "start": [float(v) for v in fit.evaluations[0]["theta"]]
            if fit.evaluations else [], "seconds": round(fit.seconds, 2), "n_solves": fit.n_solves,
            "back_substitutions": fit.back_substitutions, "newton_iterations": fit.newton_iterations,
            "worker": fit.worker, "failed": fit.error is not None}


def _key(theta) -> tuple:
    """Cache key of a parameter vector (rounded, so that start + 0 and start meet)."""
    return tuple(np.round(np.asarray(theta, float), 9))


def _standard_errors(result, corr, rows) -> np.ndarray:
    """Standard errors of the fitted parameters from the Jacobian at the solution.

    ``cov = s^2 (J^T J)^-1`` with ``s^2`` the robust cost per degree of
    freedom, inflated by the ratio of all correspondences to those of
    non-overlapping blocks: overlapping blocks share image content, so the
    information is that of the independent ones.
    """
    J = np.asarray(result.jac, float)
    m, n = J.shape
    m_ind = 3 * int(sum(np.count_nonzero(c.independent & r) for c, r in zip(corr, rows)))
    if m <= n or m_ind <= n:
        return np.full(n, np.inf)
    s2 = 2.0 * float(result.cost) / (m - n)
    cov = s2 * np.linalg.pinv(J.T @ J) * (m / m_ind)
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))
