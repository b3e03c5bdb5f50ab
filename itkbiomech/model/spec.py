"""The model specification: the recorded set-up of a study plus the extensions a diagnosis may add.

A :class:`ModelSpec` is a frozen description of everything the physics
needs beyond the mesh: stiffness per tissue label, density, anisotropy, the
chest-wall condition, the plate contact law and pose corrections, and
whether the imaged source shape carries its gravity load (so that the
unloaded state must be computed first). :func:`baseline_spec` reads the
recorded set-up of a study; the ``with_*`` methods return extended copies
(the old model is never changed).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError

__all__ = ["ModelSpec", "baseline_spec", "resolve_chest_wall", "SILICONE_OGDEN_ALPHA"]

#: The exponent of the one-term Ogden law fitted to the measured silicone EF10_100T (the thesis'
#: phantom stiffness) by ``itkbiomech validate silicone`` (5.52 on casting A, see docs/silicone.md):
#: the phantoms' hidden ``material_law`` and the diagnosis' screening point.
SILICONE_OGDEN_ALPHA = 5.5


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Parameters of a study's FE model.

    Attributes
    ----------
    c1 : tuple of (label, Pa)
        Neo-Hookean C1 per tissue label.
    density : tuple of (label, kg/m^3)
    fibre : (3,) tuple or None
        Fibre direction (source image frame) of a transversely isotropic
        material, or None for isotropic tissue.
    fibre_ratio : float
        c2 / C1 of the fibre term (see
        :class:`~itkbiomech.mechanics.materials.TransverselyIsotropic`).
    chest_wall : {"fixed", "tied", "frictionless"}
    chest_wall_ct : float
        Tangential stiffness of a tied chest wall (Pa/m).
    plate_law : {"frictionless", "frictional"}
    plate_mu, plate_ct : float
        Coulomb coefficient and stick stiffness (Pa/m) of frictional plates.
    plate_rotation : tuple of (target, plate index, (3,) degrees)
        Rotation vectors (deg) applied to a plate's normal about its point:
        a pose correction to the recorded set-up.
    loaded : bool
        The source image shows the shape loaded by the source gravity; the
        unloaded state is computed before the target load.
    ogden_alpha : float or None
        Exponent of a one-term Ogden law replacing every tissue's law, with
        the same small-strain shear modulus 2 C1 (alpha = 2 is
        neo-Hookean); None: the tissues' own laws.
    laws : tuple of (label, law, parameters)
        Tissues whose ``study.toml`` names a law other than neo-Hookean: its
        shape; its scale follows the label's C1 (so C1 estimates scale it).
    """

    c1: tuple
    density: tuple
    fibre: tuple | None = None
    fibre_ratio: float = 0.0
    chest_wall: str = "fixed"
    chest_wall_ct: float = 0.0
    plate_law: str = "frictionless"
    plate_mu: float = 0.0
    plate_ct: float = 2.9e4
    plate_rotation: tuple = ()
    loaded: bool = False
    ogden_alpha: float | None = None
    laws: tuple = ()

    def c1_of(self, label: int) -> float:
        return dict(self.c1)[int(label)]

    def with_c1(self, updates: dict) -> "ModelSpec":
        c = dict(self.c1)
        for k, v in updates.items():
            if int(k) not in c:
                raise InputError(f"label {k} is not a tissue of this model (labels {sorted(c)})")
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"C1 of label {k} must be a positive number of Pa, got {v!r}")
            c[int(k)] = float(v)
        return dataclasses.replace(self, c1=tuple(sorted(c.items())))

    def scaled_c1(self, factor: float) -> "ModelSpec":
        return self.with_c1({k: v * factor for k, v in self.c1})

    def with_fibre(self, direction, ratio: float) -> "ModelSpec":
        d = np.asarray(direction, dtype=float)
        return dataclasses.replace(self, fibre=tuple(float(x) for x in d / np.linalg.norm(d)),
                                   fibre_ratio=float(ratio))

    def with_tied_chest_wall(self, ct: float) -> "ModelSpec":
        return dataclasses.replace(self, chest_wall="tied", chest_wall_ct=float(ct))

    def with_friction(self, mu: float, ct: float | None = None) -> "ModelSpec":
        return dataclasses.replace(self, plate_law="frictional", plate_mu=float(mu),
                                   plate_ct=float(self.plate_ct if ct is None else ct))

    def with_plate_rotation(self, target: str, plate: int, rotation_deg) -> "ModelSpec":
        rest = tuple(r for r in self.plate_rotation if not (r[0] == target and r[1] == plate))
        rot = tuple(float(x) for x in rotation_deg)
        return dataclasses.replace(self, plate_rotation=rest + ((target, int(plate), rot),))

    def with_material_law(self, alpha: float) -> "ModelSpec":
        """Every tissue with a one-term Ogden law of exponent ``alpha`` (same small-strain stiffness)."""
        a = float(alpha)
        if not (np.isfinite(a) and a > 0):
            raise InputError(f"the Ogden exponent alpha must be a positive number, got {alpha!r}")
        return dataclasses.replace(self, ogden_alpha=a)

    def with_unloading(self) -> "ModelSpec":
        return dataclasses.replace(self, loaded=True)

    def describe(self) -> dict:
        """Plain JSON-able parameters."""
        d = {"c1_pa": {str(k): v for k, v in self.c1}, "density": {str(k): v for k, v in self.density},
             "chest_wall": self.chest_wall, "plate_law": self.plate_law, "loaded": self.loaded}
        if self.fibre is not None:
            d["fibre"] = list(self.fibre)
            d["fibre_ratio"] = self.fibre_ratio
        if self.chest_wall == "tied":
            d["chest_wall_ct_pa_per_m"] = self.chest_wall_ct
        if self.plate_law == "frictional":
            d["plate_mu"] = self.plate_mu
            d["plate_ct_pa_per_m"] = self.plate_ct
        if self.laws:
            d["laws"] = {str(lab): {"law": law, "parameters": list(p)} for lab, law, p in self.laws}
        if self.ogden_alpha is not None:
            d["material_law"] = "ogden-1"
            d["ogden_alpha"] = self.ogden_alpha
        if self.plate_rotation:
            d["plate_rotation_deg"] = [{"target": t, "plate": p, "rotation": list(r)}
                                       for t, p, r in self.plate_rotation]
        return d

    @classmethod
    def from_description(cls, d: dict) -> "ModelSpec":
        """The model that :meth:`describe` wrote (as ``summary.json`` records each model of a diagnosis).

        Raises
        ------
        InputError
            A description that is not one: a missing C1 or density table,
            an unknown key, a value of the wrong kind.
        """
        if not isinstance(d, dict):
            raise InputError(f"a model description must be a dict (ModelSpec.describe()), got {type(d).__name__}")
        known = {"c1_pa", "density", "chest_wall", "plate_law", "loaded", "fibre", "fibre_ratio",
                 "chest_wall_ct_pa_per_m", "plate_mu", "plate_ct_pa_per_m", "laws", "material_law", "ogden_alpha",
                 "plate_rotation_deg"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown key(s) {unknown} in the model description; expected some of {sorted(known)}")
        try:
            kw = {"c1": tuple(sorted((int(k), float(v)) for k, v in d["c1_pa"].items())),
                  "density": tuple(sorted((int(k), float(v)) for k, v in d["density"].items())),
                  "chest_wall": str(d.get("chest_wall", "fixed")), "plate_law": str(d.get("plate_law", "frictionless")),
                  "loaded": bool(d.get("loaded", False))}
            if d.get("fibre") is not None:
                kw.update(fibre=tuple(float(x) for x in d["fibre"]), fibre_ratio=float(d.get("fibre_ratio", 0.0)))
            if "chest_wall_ct_pa_per_m" in d:
                kw["chest_wall_ct"] = float(d["chest_wall_ct_pa_per_m"])
            if "plate_mu" in d:
                kw["plate_mu"] = float(d["plate_mu"])
            if "plate_ct_pa_per_m" in d:
                kw["plate_ct"] = float(d["plate_ct_pa_per_m"])
            if "laws" in d:
                kw["laws"] = tuple(sorted((int(k), str(v["law"]), tuple(float(p) for p in v["parameters"]))
                                          for k, v in d["laws"].items()))
            if d.get("ogden_alpha") is not None:
                kw["ogden_alpha"] = float(d["ogden_alpha"])
            if "plate_rotation_deg" in d:
                kw["plate_rotation"] = tuple((str(r["target"]), int(r["plate"]), tuple(float(x) for x in r["rotation"]))
                                             for r in d["plate_rotation_deg"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"the model description is incomplete or malformed ({type(exc).__name__}: {exc}); "
                             "expected what ModelSpec.describe() writes") from None
        if kw["chest_wall"] not in ("fixed", "tied", "frictionless"):
            raise InputError(f"chest_wall must be fixed, tied or frictionless, got {kw['chest_wall']!r}")
        if kw["plate_law"] not in ("frictionless", "frictional"):
            raise InputError(f"plate_law must be frictionless or frictional, got {kw['plate_law']!r}")
        return cls(**kw)


def baseline_spec(study) -> ModelSpec:
    """The model exactly as the study records it; tissues without a C1 start from the bulk value.

    The bulk tissue is the first ``[tissues]`` entry with a known C1 (the
    study format lists the bulk first).
    """
    known = [t for t in study.tissues if t.c1_pa is not None]
    if not known:
        raise InputError(f"study {study.name!r}: no tissue has a C1; give at least the bulk tissue's c1 (Pa)")
    bulk = known[0].c1_pa
    c1 = tuple(sorted((t.label, t.c1_pa if t.c1_pa is not None else bulk) for t in study.tissues))
    dens = tuple(sorted((t.label, t.density if t.density is not None else 1000.0) for t in study.tissues))
    cw = study.chest_wall
    # a target with a measured mu keeps its own law (model.problem.plate_law); the model's law is the others'
    contact = {t.contact for t in study.targets if t.plates and getattr(t, "mu", None) is None}
    law = "frictionless" if not contact or contact == {None} or contact == {"frictionless"} else contact.pop()
    if law not in ("frictionless", "frictional"):
        raise InputError(f"plate contact {law!r} is not supported by the diagnosis (frictionless or frictional)")
    laws = tuple(sorted((t.label, t.law, tuple(t.parameters)) for t in study.tissues
                        if getattr(t, "law", None) not in (None, "neo-hookean")))
    return ModelSpec(c1=c1, density=dens, laws=laws, chest_wall=cw.condition if cw else "fixed",
                     chest_wall_ct=float(cw.ct_pa_per_m or 0.0) if cw else 0.0, plate_law=law,
                     loaded=bool(study.source.loaded) and any(g != 0 for g in study.source.gravity))


def resolve_chest_wall(study):
    """The study with its chest-wall surface file (if any) as an absolute path, for worker processes."""
    cw = study.chest_wall
    if cw is None or cw.surface is None:
        return study
    return dataclasses.replace(study, chest_wall=dataclasses.replace(cw, surface=str(study.path(cw.surface))))

