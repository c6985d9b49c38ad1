"""The pipeline variants of a scene: every obstacle's errors from one estimator pipeline.

A variant names a pipeline and, after `+common`, the robot's localisation error:

- `injected`: the scene's own injected errors at rho = 0 (calibrated and independent: the
  baseline);
- `difference`: a finite-difference velocity (sigma_z, window m);
- `kalman`: a constant-velocity Kalman filter whose model is the truth's (sigma_z, q);
- `mismatched`: the same filter on a truth that accelerates with q_true = q_ratio q.

Each obstacle keeps its lane, start, speed and box; its errors are replaced (with
`dataclasses.replace`) by the variant's, on the along axis, and on the across axis where
the scene's obstacle has across errors, scaled by the obstacle's own across/along ratio
(diagonal: 0.15 / 0.30 = 1/2). Values that the variant's pipeline has not are reset to
their defaults (so that the variant is a scene file, `scene_toml`). The model refuses a
Kalman filter with a common error (`Scene`): such a variant is not run, for that reason.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from sim.model.scene import MAX_WINDOW, Common, Obstacle, Scene
from sim.options import check_value

BASES = ("injected", "difference", "kalman", "mismatched")
COMMON = "+common"
VARIANTS = (*BASES, *(b + COMMON for b in BASES))
ESTIMATOR = {"injected": "injected", "difference": "difference", "kalman": "kalman",
             "mismatched": "kalman"}  # fmt: skip
_DEFAULTS = {f.name: f.default for f in fields(Obstacle)}


def parse_variant(text: str) -> str:
    """A variant's name as written, checked."""
    text = text.strip()
    if text not in VARIANTS:
        raise ValueError(f"'{text}' is not a pipeline variant; valid: {', '.join(VARIANTS)}")
    return text


def base_of(variant: str) -> str:
    """The pipeline of a variant, without its common error (`kalman+common` -> `kalman`)."""
    return variant.removesuffix(COMMON)


def has_common(variant: str) -> bool:
    return variant.endswith(COMMON)


def estimator_of(variant: str) -> str:
    """The scene pipeline a variant runs: injected, difference or kalman."""
    return ESTIMATOR[base_of(variant)]


def serves(variant: str, interface: str) -> bool:
    """Whether `interface` applies to the variant (tracker: a Kalman filter's P only)."""
    return interface.partition(":")[0] != "tracker" or estimator_of(variant) == "kalman"


def slug(variant: str) -> str:
    """The variant as a name part (`difference+common` -> `difference-common`)."""
    return variant.replace("+", "-")


@dataclass(frozen=True)
class PipelineParameters:
    """The pipelines' parameters, chosen so that their reports are near section 4's
    sigma_p = 0.30 m and sigma_v = 0.20 m/s at dt = 0.2 s.

    Attributes:
        difference_sigma_z: Detection noise of the difference pipeline [m].
        window: Its window m [steps].
        kalman_sigma_z: Detection noise of the Kalman pipelines [m].
        q: The filter's acceleration noise [m/s^2] (the truth's too when matched).
        q_ratio: q_true / q of the mismatched filter.
        common_phi: The localisation error's AR(1) coefficient per step.
        common_sigma: Its stationary sd per route axis [m].
    """

    difference_sigma_z: float = 0.25
    window: int = 5
    kalman_sigma_z: float = 0.5
    q: float = 0.3
    q_ratio: float = 2.0
    common_phi: float = 0.9
    common_sigma: float = 0.2

    def __post_init__(self) -> None:
        positive = dict(lo=0.0, lo_open=True, hi=1e12)
        for name in ("difference_sigma_z", "kalman_sigma_z", "q", "q_ratio", "common_sigma"):
            check_value(f"PipelineParameters.{name}", getattr(self, name), **positive)
        check_value("PipelineParameters.window", self.window, kind=int, lo=1, hi=MAX_WINDOW)
        check_value("PipelineParameters.common_phi", self.common_phi, lo=0.0, hi=1.0,
                    hi_open=True)  # fmt: skip

    @property
    def common(self) -> Common:
        return Common(phi=self.common_phi, sigma=self.common_sigma)


def across_ratio(o: Obstacle) -> float:
    """The obstacle's across/along error ratio (0: an exact across axis)."""
    if o.exact(1):
        return 0.0
    if o.pipeline == "injected":
        return o.sigma_p[1] / o.sigma_p[0]
    return o.sigma_z[1] / o.sigma_z[0]


def variant_obstacle(o: Obstacle, variant: str, params: PipelineParameters) -> Obstacle:
    """Obstacle `o` with the variant's errors (its lane, start, speed and box kept)."""
    base, ratio = base_of(variant), across_ratio(o)
    values = {k: _DEFAULTS[k] for k in ("sigma_z", "window", "q", "q_true", "regime")}
    values |= {"regimes": (), "rho": None, "pipeline": estimator_of(variant)}
    if base == "injected":
        if o.pipeline != "injected":  # a pipeline obstacle's injected errors: section 4's
            values |= {"sigma_p": _DEFAULTS["sigma_p"], "sigma_v": _DEFAULTS["sigma_v"]}
        return replace(o, **values)
    values |= {"sigma_p": _DEFAULTS["sigma_p"], "sigma_v": _DEFAULTS["sigma_v"]}
    if base == "difference":
        sz = params.difference_sigma_z
        values |= {"sigma_z": (sz, sz * ratio), "window": params.window}
    else:
        sz, q = params.kalman_sigma_z, params.q
        values |= {"sigma_z": (sz, sz * ratio), "q": (q, q * ratio)}
        if base == "mismatched":
            values["q_true"] = (q * params.q_ratio, q * params.q_ratio * ratio)
    return replace(o, **values)


def variant_scene(scene: Scene, variant: str, params: PipelineParameters) -> Scene:
    """The scene with every obstacle's errors from the variant's pipeline.

    Raises:
        ValueError: a variant the model refuses (a Kalman filter with a common error, or
            one whose covariance float64 cannot compute), its message the model's reason.
    """
    from sim.engines.scene_run import check_pipelines

    obstacles = tuple(variant_obstacle(o, variant, params) for o in scene.obstacles)
    out = Scene(
        name=f"{scene.name}-{slug(variant)}",
        robot=scene.robot,
        obstacles=obstacles,
        source=f"{scene.name} ({scene.source}) under the pipeline variant '{variant}'",
        common=params.common if has_common(variant) else None,
    )
    check_pipelines(out)
    return out
