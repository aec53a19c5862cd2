"""The plant as a value: every physical parameter and every effect outside the rigid-body model.

A :class:`Plant` is built once at the edge (the CLI or ``gymnasium.make``) from a JSON-able
*spec* and passed down; nobody rebuilds it from a scalar. A spec is a flat dict of **dotted keys**
(SI units) that names only what differs from its ``"base"``::

    {"base": "nominal", "link1.damping": 0.06, "maccepa.spring_constant": 700.0,
     "servo.bandwidth": [14, 17.5], "delay_steps": 1, "scale": {"link2.mass": 1.1}}

``"base"`` is ``"nominal"`` (Table 1's left columns) or ``"true"`` (its right column, Δm −0.15 kg);
``"mass_change"`` [kg] is shorthand for the point-mass rule on link 1
(:func:`brachiation_env.params.link1_with_mass_change`); absolute keys are applied next, then
``"scale"`` (factors on the resolved values). :meth:`Plant.spec` gives the **resolved** spec:
every key, absolute, so ``Plant.from_spec(p.spec()) == p`` and a run's record re-makes its
plant. Keys, units, allowed ranges and the formulas of the effects: :data:`SPEC_KEYS` and
``docs/plant.md``.

Effects outside the rigid-body model act in the env (:class:`brachiation_env.env.BrachiationEnv`),
drawn from its ``np_random``: command delay (``delay_steps`` control periods), command noise and
sensor noise (std per entry), external torque pulses, and drift of parameters between episodes
(each reset computes the episode's value from the base value; nothing compounds).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from numbers import Real
from pathlib import Path
from typing import Any

import numpy as np

from .params import (
    TABLE1_MASS_CHANGE,
    BrachiatorParams,
    CommandBox,
    LinkParams,
    MaccepaParams,
    RobotParams,
    ServoParams,
    link1_with_mass_change,
    nominal_params,
    true_params,
)

__all__ = [
    "Plant",
    "Perturbations",
    "Drift",
    "DRIFT_SCHEDULES",
    "PLANT_BASES",
    "SPEC_KEYS",
    "resolve_plant",
    "load_plant_spec",
]

#: Named bases of a spec.
PLANT_BASES = ("nominal", "true")
#: Schedules of :class:`Drift`.
DRIFT_SCHEDULES = ("constant", "linear", "random_walk", "cyclic")


def _finite(value: float) -> bool:
    return math.isfinite(value)


#: Every dotted key of the physical parameters: (number of entries, unit, allowed range as
#: text, check of one entry). The dataclasses check again on construction.
_PHYSICAL: dict[str, tuple[int, str, str, Callable[[float], bool]]] = {}
for _link in ("link1", "link2"):
    _PHYSICAL.update(
        {
            f"{_link}.mass": (1, "kg", "> 0", lambda v: _finite(v) and v > 0),
            f"{_link}.inertia": (1, "kg m^2 about the COM", "> 0", lambda v: _finite(v) and v > 0),
            f"{_link}.com": (1, "m from the proximal joint", "in [0, length]", _finite),
            f"{_link}.length": (1, "m", "> 0", lambda v: _finite(v) and v > 0),
            f"{_link}.damping": (1, "N m s/rad", ">= 0", lambda v: _finite(v) and v >= 0),
            f"{_link}.coulomb": (1, "N m", ">= 0", lambda v: _finite(v) and v >= 0),
        }
    )
_PHYSICAL.update(
    {
        "gravity": (1, "m/s^2", ">= 0", lambda v: _finite(v) and v >= 0),
        "coulomb_velocity": (1, "rad/s", "> 0", lambda v: _finite(v) and v > 0),
        "maccepa.spring_constant": (1, "N/m", "> 0", lambda v: _finite(v) and v > 0),
        "maccepa.lever_length": (
            1,
            "m",
            "> 0 and < pin_displacement",
            lambda v: _finite(v) and v > 0,
        ),
        "maccepa.pin_displacement": (1, "m", "> lever_length", lambda v: _finite(v) and v > 0),
        "maccepa.drum_radius": (1, "m", "> 0", lambda v: _finite(v) and v > 0),
        "servo.bandwidth": (2, "rad/s", "> 0", lambda v: _finite(v) and v > 0),
        "servo.load_sensitivity": (2, "1/(N m)^2", ">= 0", lambda v: _finite(v) and v >= 0),
        "command.u_min": (2, "rad", "< u_max", _finite),
        "command.u_max": (2, "rad", "> u_min", _finite),
    }
)
#: Effects outside the rigid-body model (same layout).
_EFFECTS: dict[str, tuple[int, str, str, Callable[[float], bool]]] = {
    "delay_steps": (1, "control periods", "an int in [0, 50]", lambda v: v == int(v) and 0 <= v <= 50),
    "command_noise": (2, "rad (std per command entry)", ">= 0", lambda v: _finite(v) and v >= 0),
    "sensor_noise": (8, "rad, rad/s (std per state entry)", ">= 0", lambda v: _finite(v) and v >= 0),
    "perturbation.count": (1, "pulses per episode", "an int in [0, 1000]", lambda v: v == int(v) and 0 <= v <= 1000),
    "perturbation.width": (1, "s", "> 0", lambda v: _finite(v) and v > 0),
    "perturbation.amplitude": (2, "N m (min, max of |τ|)", "0 <= min <= max", lambda v: _finite(v) and v >= 0),
}  # fmt: skip
#: Every scalar or vector key of a spec: ``{key: (entries, unit, allowed)}`` (plus ``base``,
#: ``mass_change``, ``scale`` and ``drift``, see the module docstring).
SPEC_KEYS: dict[str, tuple[int, str, str]] = {
    k: v[:3] for k, v in {**_PHYSICAL, **_EFFECTS}.items()
}
_META_KEYS = ("base", "mass_change", "scale", "drift")


@dataclass(frozen=True)
class Perturbations:
    """Random external torque pulses on both joints, drawn anew at every reset.

    ``count`` pulses per episode, each a rectangular pulse of ``width`` seconds starting at a
    uniformly drawn time in the episode, with a torque on each joint drawn uniformly in
    ``±[amplitude[0], amplitude[1]]`` N m (random sign), held over the control periods it
    overlaps (see docs/plant.md).
    """

    count: int = 0  # pulses per episode
    width: float = 0.05  # [s]
    amplitude: tuple[float, float] = (0.0, 0.0)  # [N m] range of |τ| per joint


@dataclass(frozen=True)
class Drift:
    """A parameter that changes from one episode to the next (the env's ``reset``).

    The value in episode ``e`` (0 for the first reset) is computed from the spec's value ``v0``:

    * ``"constant"``: ``v0``;
    * ``"linear"``: ``v0 (1 + rate e)``;
    * ``"random_walk"``: ``v0 (1 + rate Σ_{i<n} ξ_i)`` at the env's n-th reset (n = 0 for the
      first, which has ``v0``), ξ_i ~ N(0, 1) drawn from the env's ``np_random`` at reset
      i + 1 (the walk's increments, not the value, accumulate; it steps once per reset,
      whatever ``episode`` a reset is given);
    * ``"cyclic"``: ``v0 (1 + rate sin(2π e / period))``.

    Attributes:
        key: A physical dotted key (``SPEC_KEYS``; vector keys drift every entry).
        schedule: One of :data:`DRIFT_SCHEDULES`.
        rate: Relative change (per episode for ``"linear"``; the step std of the walk; the
            amplitude of ``"cyclic"``).
        period: Episodes per cycle (``"cyclic"`` only).
    """

    key: str
    schedule: str = "linear"
    rate: float = 0.0
    period: float = 10.0

    def factor(self, episode: int, walk: float = 0.0) -> float:
        """The factor on the base value in ``episode`` (``walk``: Σ ξ_i of the random walk)."""
        if self.schedule == "constant":
            return 1.0
        if self.schedule == "linear":
            return 1.0 + self.rate * episode
        if self.schedule == "random_walk":
            return 1.0 + self.rate * walk
        return 1.0 + self.rate * math.sin(2.0 * math.pi * episode / self.period)


def _spec_error(key: str, msg: str, value: Any) -> ValueError:
    return ValueError(f"plant spec key {key!r}: {msg}, got {value!r}")


def _number(key: str, v: Any) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, Real):
        raise _spec_error(key, "must be a real number", v)
    return float(v)


def _entries(key: str, v: Any, n: int) -> tuple[float, ...]:
    """``v`` as ``n`` floats (a scalar for ``n == 1``, a list of ``n`` numbers otherwise)."""
    if n == 1:
        return (_number(key, v),)
    if isinstance(v, (str, bytes)) or not isinstance(v, (list, tuple, np.ndarray)) or len(v) != n:
        raise _spec_error(key, f"must be a list of {n} numbers", v)
    return tuple(_number(f"{key}[{i}]", a) for i, a in enumerate(v))


@dataclass(frozen=True)
class Plant:
    """The robot a controller runs on: physical parameters plus the effects around them.

    Attributes:
        params: Subsystem-1 parameters (Table 1's link order; the env flips them for
            subsystem 2), incl. Coulomb friction and load-dependent servos.
        delay_steps: Command delay in control periods: the command given at sample k is applied
            over the step starting at sample k + d (docs/plant.md: what acts before).
        command_noise: Std [rad] of i.i.d. Gaussian noise on each applied command entry
            (clipped to the command box).
        sensor_noise: Std per state entry of i.i.d. Gaussian noise on the observed state.
        perturbation: External torque pulses.
        drift: Parameters that change between episodes.
    """

    params: BrachiatorParams = field(default_factory=BrachiatorParams)
    delay_steps: int = 0
    command_noise: tuple[float, float] = (0.0, 0.0)
    sensor_noise: tuple[float, ...] = (0.0,) * 8
    perturbation: Perturbations = field(default_factory=Perturbations)
    drift: tuple[Drift, ...] = ()

    # --- construction ---------------------------------------------------------------------

    @classmethod
    def nominal(cls) -> Plant:
        """Table 1's nominal model, no other effect."""
        return cls(nominal_params())

    @classmethod
    def true(cls, mass_change: float = TABLE1_MASS_CHANGE) -> Plant:
        """Link 1 changed by ``mass_change`` kg (Table 1's right column by default)."""
        return cls(true_params(mass_change))

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any]) -> Plant:
        """Build a plant from a spec dict (module docstring); ``ValueError`` names a bad key."""
        if not isinstance(spec, Mapping):
            raise TypeError(f"a plant spec must be a dict, got {type(spec).__name__}")
        unknown = sorted(set(spec) - set(SPEC_KEYS) - set(_META_KEYS))
        if unknown:
            raise ValueError(
                f"unknown plant spec key(s) {unknown}; allowed: {sorted(SPEC_KEYS)} and "
                f"{list(_META_KEYS)}"
            )
        base = spec.get("base", "nominal")
        if base not in PLANT_BASES:
            raise _spec_error("base", f"must be one of {PLANT_BASES}", base)
        params = nominal_params() if base == "nominal" else true_params()
        if "mass_change" in spec:
            dm = _number("mass_change", spec["mass_change"])
            try:
                link1 = link1_with_mass_change(dm, params.robot.link1)
            except ValueError as err:
                raise _spec_error("mass_change", str(err), spec["mass_change"]) from None
            params = replace(params, robot=replace(params.robot, link1=link1))
        values = _flatten(params, Plant())
        for key in SPEC_KEYS:
            if key in spec:
                values[key] = _entries(key, spec[key], SPEC_KEYS[key][0])
        scale = spec.get("scale", {})
        if not isinstance(scale, Mapping):
            raise _spec_error("scale", "must be a dict of dotted key -> factor", scale)
        for key, factor in scale.items():
            if key not in _PHYSICAL:
                raise _spec_error("scale", f"can scale only physical keys {sorted(_PHYSICAL)}", key)
            fac = _number(f"scale.{key}", factor)
            if not (math.isfinite(fac) and fac >= 0):
                raise _spec_error(f"scale.{key}", "must be a finite factor >= 0", factor)
            values[key] = tuple(v * fac for v in values[key])
        for key, (_n, unit, allowed, ok) in {**_PHYSICAL, **_EFFECTS}.items():
            if not all(ok(v) for v in values[key]):
                raise _spec_error(key, f"must be {allowed} [{unit}]", _unflat(values[key]))
        drift = _drifts(spec.get("drift", []))
        return _build(values, drift)

    @classmethod
    def from_json(cls, path: str | Path) -> Plant:
        """Read a spec file (a spec dict, or a run's ``results.json`` with ``config.plant_spec``)."""
        return cls.from_spec(load_plant_spec(path))

    # --- views ----------------------------------------------------------------------------

    def spec(self) -> dict[str, Any]:
        """The resolved spec: every key (``SPEC_KEYS``), absolute SI values, plus ``drift``."""
        out: dict[str, Any] = {k: _unflat(v) for k, v in _flatten(self.params, self).items()}
        out["delay_steps"] = int(out["delay_steps"])
        out["perturbation.count"] = int(out["perturbation.count"])
        out["drift"] = [
            {"key": d.key, "schedule": d.schedule, "rate": d.rate, "period": d.period}
            for d in self.drift
        ]
        return out

    def differences(self, base: Plant | None = None) -> dict[str, Any]:
        """The entries of :meth:`spec` that differ from ``base``'s (default: the nominal plant)."""
        ref = (base or Plant.nominal()).spec()
        return {k: v for k, v in self.spec().items() if ref.get(k) != v}

    def to_json(self, path: str | Path) -> None:
        """Write :meth:`spec` as JSON."""
        Path(path).write_text(json.dumps(self.spec(), indent=2))

    @property
    def is_rigid_body(self) -> bool:
        """True when the plant has no effect outside its rigid-body model (a model can be exact)."""
        return (
            self.delay_steps == 0
            and not any(self.command_noise)
            and not any(self.sensor_noise)
            and self.perturbation.count == 0
            and not self.drift
        )

    def at_episode(self, episode: int, walk: Mapping[str, float] | None = None) -> Plant:
        """The plant of episode ``episode`` under :attr:`drift` (``walk``: Σξ per drifting key)."""
        if not self.drift:
            return self
        values = _flatten(self.params, self)
        base = dict(values)
        for d in self.drift:
            fac = d.factor(episode, 0.0 if walk is None else float(walk.get(d.key, 0.0)))
            values[d.key] = tuple(v * fac for v in base[d.key])
        for key, (_n, unit, allowed, ok) in _PHYSICAL.items():
            if not all(ok(v) for v in values[key]):
                raise _spec_error(
                    key, f"drifted in episode {episode} out of its range {allowed} [{unit}]",
                    _unflat(values[key]),
                )  # fmt: skip
        return replace(_build(values, ()), drift=self.drift)


def _unflat(v: tuple[float, ...]) -> Any:
    return v[0] if len(v) == 1 else list(v)


def _flatten(p: BrachiatorParams, plant: Plant) -> dict[str, tuple[float, ...]]:
    """Every key of :data:`SPEC_KEYS` as a tuple of floats."""
    r, m, s, b = p.robot, p.maccepa, p.servo, p.box
    out: dict[str, tuple[float, ...]] = {}
    for name, link in (("link1", r.link1), ("link2", r.link2)):
        for attr in ("mass", "inertia", "com", "length", "damping", "coulomb"):
            out[f"{name}.{attr}"] = (float(getattr(link, attr)),)
    out["gravity"] = (r.gravity,)
    out["coulomb_velocity"] = (r.coulomb_velocity,)
    for attr in ("spring_constant", "lever_length", "pin_displacement", "drum_radius"):
        out[f"maccepa.{attr}"] = (float(getattr(m, attr)),)
    out["servo.bandwidth"] = tuple(float(a) for a in s.bandwidth)
    out["servo.load_sensitivity"] = tuple(float(a) for a in s.load_sensitivity)
    out["command.u_min"] = tuple(float(a) for a in b.u_min)
    out["command.u_max"] = tuple(float(a) for a in b.u_max)
    out["delay_steps"] = (float(plant.delay_steps),)
    out["command_noise"] = tuple(float(a) for a in plant.command_noise)
    out["sensor_noise"] = tuple(float(a) for a in plant.sensor_noise)
    pert = plant.perturbation
    out["perturbation.count"] = (float(pert.count),)
    out["perturbation.width"] = (float(pert.width),)
    out["perturbation.amplitude"] = tuple(float(a) for a in pert.amplitude)
    return out


def _build(v: dict[str, tuple[float, ...]], drift: tuple[Drift, ...]) -> Plant:
    """A plant from flattened values; cross-key conditions raise ``ValueError`` naming the key."""

    def link(name: str) -> LinkParams:
        try:
            return LinkParams(
                mass=v[f"{name}.mass"][0], inertia=v[f"{name}.inertia"][0],
                length=v[f"{name}.length"][0], com=v[f"{name}.com"][0],
                damping=v[f"{name}.damping"][0], coulomb=v[f"{name}.coulomb"][0],
            )  # fmt: skip
        except ValueError:
            length = v[f"{name}.length"][0]
            raise _spec_error(
                f"{name}.com", f"must lie in [0, {name}.length = {length!r}] m", v[f"{name}.com"][0]
            ) from None

    robot = RobotParams(
        link1=link("link1"), link2=link("link2"), gravity=v["gravity"][0],
        coulomb_velocity=v["coulomb_velocity"][0],
    )  # fmt: skip
    if v["maccepa.pin_displacement"][0] <= v["maccepa.lever_length"][0]:
        raise _spec_error(
            "maccepa.pin_displacement",
            f"must exceed maccepa.lever_length = {v['maccepa.lever_length'][0]!r} (C > B)",
            v["maccepa.pin_displacement"][0],
        )
    maccepa = MaccepaParams(
        *(v[f"maccepa.{a}"][0] for a in ("spring_constant", "lever_length", "pin_displacement", "drum_radius"))
    )  # fmt: skip
    servo = ServoParams(
        bandwidth=v["servo.bandwidth"],  # type: ignore[arg-type]
        load_sensitivity=v["servo.load_sensitivity"],  # type: ignore[arg-type]
    )
    if not all(lo < hi for lo, hi in zip(v["command.u_min"], v["command.u_max"], strict=True)):
        raise _spec_error(
            "command.u_min", "must be below command.u_max entry by entry", list(v["command.u_min"])
        )
    box = CommandBox(v["command.u_min"], v["command.u_max"])  # type: ignore[arg-type]
    amp = v["perturbation.amplitude"]
    if amp[0] > amp[1]:
        raise _spec_error("perturbation.amplitude", "must be [min, max] with min <= max", list(amp))
    return Plant(
        params=BrachiatorParams(robot=robot, maccepa=maccepa, servo=servo, box=box),
        delay_steps=int(v["delay_steps"][0]),
        command_noise=v["command_noise"],  # type: ignore[arg-type]
        sensor_noise=v["sensor_noise"],
        perturbation=Perturbations(
            int(v["perturbation.count"][0]),
            v["perturbation.width"][0],
            amp,  # type: ignore[arg-type]
        ),
        drift=drift,
    )


def _drifts(raw: Any) -> tuple[Drift, ...]:
    if isinstance(raw, Mapping):
        raw = [raw]
    if not isinstance(raw, (list, tuple)):
        raise _spec_error("drift", "must be a list of {key, schedule, rate, period} dicts", raw)
    out: list[Drift] = []
    for i, d in enumerate(raw):
        name = f"drift[{i}]"
        if not isinstance(d, Mapping):
            raise _spec_error(name, "must be a dict {key, schedule, rate, period}", d)
        bad = sorted(set(d) - {"key", "schedule", "rate", "period"})
        if bad:
            raise _spec_error(name, "allowed fields: key, schedule, rate, period", bad)
        key = d.get("key")
        if not isinstance(key, str) or key not in _PHYSICAL:
            raise _spec_error(f"{name}.key", f"must be a physical key {sorted(_PHYSICAL)}", key)
        schedule = d.get("schedule", "linear")
        if schedule not in DRIFT_SCHEDULES:
            raise _spec_error(f"{name}.schedule", f"must be one of {DRIFT_SCHEDULES}", schedule)
        rate = _number(f"{name}.rate", d.get("rate", 0.0))
        period = _number(f"{name}.period", d.get("period", 10.0))
        if not math.isfinite(rate):
            raise _spec_error(f"{name}.rate", "must be finite", rate)
        if not (math.isfinite(period) and period > 0):
            raise _spec_error(f"{name}.period", "must be > 0 episodes", period)
        if any(o.key == key for o in out):
            raise _spec_error(f"{name}.key", "is drifted twice; one schedule per key", key)
        out.append(Drift(str(key), str(schedule), rate, period))
    return tuple(out)


def _decode_json(text: str, where: str) -> Any:
    """``json.loads(text)``; malformed or too deeply nested JSON is a ``ValueError`` naming ``where``."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{where} is not valid JSON: {err}") from None
    except RecursionError:  # deeper than the decoder recurses: no spec is nested like that
        raise ValueError(
            f"{where} is nested too deeply to be read; a spec is a JSON object of dotted keys"
        ) from None


def load_plant_spec(path: str | Path) -> dict[str, Any]:
    """A spec dict from a JSON file: the file itself, or a run record's ``config.plant_spec``."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read plant spec file {str(path)!r}: {err}") from None
    data = _decode_json(text, f"plant spec file {str(path)!r}")
    if isinstance(data, dict) and isinstance(data.get("config"), dict):
        if "plant_spec" not in data["config"]:
            raise ValueError(f"run record {str(path)!r} has no config.plant_spec")
        data = data["config"]["plant_spec"]
    if not isinstance(data, dict):
        raise ValueError(f"plant spec file {str(path)!r} must hold a JSON object")
    return data


def _json_kind(text: str) -> str | None:
    """The JSON type of ``text`` (``"array"``, ``"number"``, ...), ``None`` if not JSON."""
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        return None
    names = {list: "array", dict: "object", str: "string", bool: "boolean", type(None): "null"}
    return names.get(type(value), "number")


def resolve_plant(value: Any) -> Plant:
    """A :class:`Plant` from what a user passes.

    Accepts a ``Plant``; ``"true"`` / ``"nominal"``; a spec dict; inline JSON text (starting
    with ``{``); or a path to a JSON file (a spec, or a run's ``results.json``).
    """
    if isinstance(value, Plant):
        return value
    if isinstance(value, Mapping):
        return Plant.from_spec(value)
    if isinstance(value, (str, Path)):
        text = str(value).strip()
        if text in PLANT_BASES:
            return Plant.from_spec({"base": text})
        if text.startswith("{"):
            where = f"inline plant spec {text[:120]!r}... ({len(text)} characters)"
            return Plant.from_spec(_decode_json(text, where))
        try:
            is_file = Path(text).is_file()
        except (OSError, ValueError) as e:  # a name too long, no permission, a NUL
            why = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            raise ValueError(f"plant: cannot look at the file {text[:120]!r}: {why}") from None
        if not is_file:
            kind = _json_kind(text)
            if kind is not None:  # JSON, but not an object: say so rather than "no file '[]'"
                raise ValueError(
                    f"an inline plant spec must be a JSON object {{...}}, got JSON {kind} {text!r}"
                )
            raise ValueError(
                f"plant must be 'true', 'nominal', inline JSON or a JSON file; no file {text!r}"
            )
        return Plant.from_json(text)
    raise TypeError(
        f"plant must be a Plant, a spec dict, 'true'/'nominal', inline JSON or a path, got "
        f"{type(value).__name__}"
    )
