"""The scenario file `hotstick.scenario/1`: parsed into frozen dataclasses, or refused with a reason.

Structure is checked against the JSON Schema shipped beside this module (one source of truth for
the format); meaning is checked here (unique names, segments of non-zero length, references that
exist, start configurations within the joint range). Every refusal names the field, the value and
the reason, so `hotstick scenarios validate` can print it without a traceback.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hotstick.core.clearance import ClearanceError, minimum_approach_distance_m
from hotstick.core.robot import Q_MAX_RAD, Q_MIN_RAD, ToolSpec

SCHEMA_ID = "hotstick.scenario/1"
DEFAULT_POSITION_UNCERTAINTY_M = 0.02
REGION_HALF_WIDTH_DEG = 15.0


class ScenarioError(ValueError):
    """A scenario that breaks the format; `field`, `value` and `reason` say where and why."""

    def __init__(self, source: str, field: str, value: Any, reason: str) -> None:
        self.source, self.field, self.value, self.reason = source, field, value, reason
        shown = json.dumps(value) if _jsonable(value) else repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        super().__init__(f"{source}: {field or '<file>'} = {shown}: {reason}")


def _jsonable(v: Any) -> bool:
    try:
        json.dumps(v)
    except (TypeError, ValueError):
        return False
    return True


@dataclass(frozen=True)
class Conductor:
    """An energized conductor: a capsule between p0 and p1."""

    name: str
    p0: np.ndarray
    p1: np.ndarray
    radius_m: float


@dataclass(frozen=True)
class Obstacle:
    """An insulator, pole or cross-arm: a cylinder (p0, p1, radius) or a yawed box."""

    name: str
    shape: str
    p0: np.ndarray | None = None
    p1: np.ndarray | None = None
    radius_m: float | None = None
    center: np.ndarray | None = None
    half_extents_m: np.ndarray | None = None
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Episode:
    """A fixed evaluation episode: where the tip must go and where the arm starts."""

    target_xyz: np.ndarray
    q0_rad: np.ndarray
    region: int
    target_conductor: str | None


@dataclass(frozen=True)
class Scenario:
    """A whole scene in the base frame. `clearance_m` is always resolved (table or explicit)."""

    name: str
    voltage_kv: float
    clearance_m: float
    position_uncertainty_m: float
    tool: ToolSpec | None
    conductors: tuple[Conductor, ...]
    obstacles: tuple[Obstacle, ...]
    episodes: tuple[Episode, ...] = field(default=())
    clearance_from_table: bool = True

    def conductor(self, name: str) -> Conductor:
        """The conductor of that name."""
        for c in self.conductors:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """The scenario as its file format (round-trips through `parse_scenario`)."""

        def lst(a: np.ndarray | None) -> list[float] | None:
            return None if a is None else [float(x) for x in a]

        obstacles: list[dict[str, Any]] = []
        for o in self.obstacles:
            if o.shape == "box":
                obstacles.append(
                    {
                        "name": o.name,
                        "shape": "box",
                        "center": lst(o.center),
                        "half_extents_m": lst(o.half_extents_m),
                        "yaw_rad": float(o.yaw_rad),
                    }
                )
            else:
                obstacles.append(
                    {
                        "name": o.name,
                        "shape": "cylinder",
                        "p0": lst(o.p0),
                        "p1": lst(o.p1),
                        "radius_m": o.radius_m,
                    }
                )
        return {
            "schema": SCHEMA_ID,
            "name": self.name,
            "voltage_kv": self.voltage_kv,
            "clearance_m": None if self.clearance_from_table else self.clearance_m,
            "position_uncertainty_m": self.position_uncertainty_m,
            "tool": None if self.tool is None else {"length_m": self.tool.length_m, "radius_m": self.tool.radius_m},
            "conductors": [
                {"name": c.name, "p0": lst(c.p0), "p1": lst(c.p1), "radius_m": c.radius_m} for c in self.conductors
            ],
            "obstacles": obstacles,
            "episodes": [
                {
                    "target_xyz": lst(e.target_xyz),
                    "q0_rad": lst(e.q0_rad),
                    "region": e.region,
                    **({"target_conductor": e.target_conductor} if e.target_conductor else {}),
                }
                for e in self.episodes
            ],
        }


def region_of(target_xyz: np.ndarray) -> int:
    """The paper's regions by azimuth: 1 middle (|az| <= 15 deg), 2 right (below -15), 3 left."""
    az = math.degrees(math.atan2(float(target_xyz[1]), float(target_xyz[0])))
    if abs(az) <= REGION_HALF_WIDTH_DEG:
        return 1
    return 2 if az < 0 else 3


@lru_cache(maxsize=1)
def json_schema() -> dict[str, Any]:
    """The JSON Schema of the format, as shipped with the package."""
    text = resources.files(__package__).joinpath("scenario.schema.json").read_text(encoding="utf-8")
    return json.loads(text)


def _path(parts: Any) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _check_structure(raw: Any, source: str) -> None:
    import jsonschema  # imported here: only the boundary needs it

    validator = jsonschema.Draft202012Validator(json_schema())
    errors = sorted(validator.iter_errors(raw), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if not errors:
        return
    err = jsonschema.exceptions.best_match(errors)
    # Descend into if/then and $ref failures so the message names the innermost field.
    while err.context:
        err = jsonschema.exceptions.best_match(err.context)
    raise ScenarioError(source, _path(err.absolute_path), err.instance, err.message)


def _finite(v: Any, where: str, source: str) -> None:
    arr = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(source, where, v, "must be finite numbers")


def parse_scenario(raw: Any, source: str = "<scenario>") -> Scenario:
    """Check a decoded scenario document and build the `Scenario`; raises `ScenarioError`."""
    if not isinstance(raw, dict):
        raise ScenarioError(source, "", type(raw).__name__, "a scenario is a JSON/YAML object (mapping)")
    if raw.get("schema") != SCHEMA_ID:
        raise ScenarioError(source, "schema", raw.get("schema"), f"must be '{SCHEMA_ID}'")
    _check_structure(raw, source)

    names: dict[str, str] = {}

    def unique(name: str, where: str) -> None:
        if name in names:
            raise ScenarioError(source, where, name, f"name already used by {names[name]}")
        names[name] = where

    conductors = []
    for i, c in enumerate(raw["conductors"]):
        where = f"conductors[{i}]"
        unique(c["name"], where + ".name")
        for k in ("p0", "p1"):
            _finite(c[k], f"{where}.{k}", source)
        p0, p1 = np.array(c["p0"], float), np.array(c["p1"], float)
        if np.linalg.norm(p1 - p0) < 1e-3:
            raise ScenarioError(source, f"{where}.p1", c["p1"], "p0 and p1 must be at least 1 mm apart")
        conductors.append(Conductor(c["name"], p0, p1, float(c["radius_m"])))

    obstacles = []
    for i, o in enumerate(raw["obstacles"]):
        where = f"obstacles[{i}]"
        unique(o["name"], where + ".name")
        if o["shape"] == "box":
            _finite(o["center"], f"{where}.center", source)
            _finite(o.get("yaw_rad", 0.0), f"{where}.yaw_rad", source)
            obstacles.append(
                Obstacle(
                    o["name"],
                    "box",
                    center=np.array(o["center"], float),
                    half_extents_m=np.array(o["half_extents_m"], float),
                    yaw_rad=float(o.get("yaw_rad", 0.0)),
                )
            )
        else:
            for k in ("p0", "p1"):
                _finite(o[k], f"{where}.{k}", source)
            p0, p1 = np.array(o["p0"], float), np.array(o["p1"], float)
            if np.linalg.norm(p1 - p0) < 1e-3:
                raise ScenarioError(source, f"{where}.p1", o["p1"], "p0 and p1 must be at least 1 mm apart")
            obstacles.append(Obstacle(o["name"], "cylinder", p0=p0, p1=p1, radius_m=float(o["radius_m"])))

    voltage = float(raw["voltage_kv"])
    _finite(voltage, "voltage_kv", source)
    explicit = raw.get("clearance_m")
    if explicit is None:
        if conductors:
            try:
                clearance = minimum_approach_distance_m(voltage)
            except ClearanceError as exc:
                raise ScenarioError(source, "voltage_kv", voltage, str(exc).split(": ", 1)[-1]) from None
        else:
            clearance = 0.0  # nothing energized: the paper's pure obstacle-avoidance setting
    else:
        clearance = float(explicit)
        if conductors and voltage > 0:
            table = minimum_approach_distance_m(voltage) if voltage <= 72.5 else 0.0
            if clearance < table:
                raise ScenarioError(
                    source,
                    "clearance_m",
                    explicit,
                    f"below the table's {table} m for {voltage} kV; raise it or use null",
                )

    uncertainty = float(raw.get("position_uncertainty_m", DEFAULT_POSITION_UNCERTAINTY_M))
    tool_raw = raw.get("tool")
    tool = None if tool_raw is None else ToolSpec(float(tool_raw["length_m"]), float(tool_raw["radius_m"]))

    episodes = []
    for i, e in enumerate(raw["episodes"]):
        where = f"episodes[{i}]"
        _finite(e["target_xyz"], f"{where}.target_xyz", source)
        _finite(e["q0_rad"], f"{where}.q0_rad", source)
        target = np.array(e["target_xyz"], float)
        q0 = np.array(e["q0_rad"], float)
        bad = np.flatnonzero((q0 < Q_MIN_RAD) | (q0 > Q_MAX_RAD))
        if bad.size:
            j = int(bad[0])
            raise ScenarioError(source, f"{where}.q0_rad[{j}]", e["q0_rad"][j], "outside the joint range +-2 pi rad")
        tc = e.get("target_conductor")
        if tc is not None and tc not in {c.name for c in conductors}:
            raise ScenarioError(source, f"{where}.target_conductor", tc, "names no conductor of this scenario")
        if tc is None and conductors:
            tc = _nearest_conductor(target, conductors)
        episodes.append(Episode(target, q0, int(e.get("region", region_of(target))), tc))

    return Scenario(
        name=raw["name"],
        voltage_kv=voltage,
        clearance_m=clearance,
        position_uncertainty_m=uncertainty,
        tool=tool,
        conductors=tuple(conductors),
        obstacles=tuple(obstacles),
        episodes=tuple(episodes),
        clearance_from_table=explicit is None,
    )


def _nearest_conductor(target: np.ndarray, conductors: list[Conductor]) -> str:
    from hotstick.core.geometry import point_segment_distance

    segs = np.stack([np.stack([c.p0, c.p1]) for c in conductors])
    return conductors[int(np.argmin(point_segment_distance(target, segs)))].name


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario file (.json, or .yaml/.yml with a safe loader) and parse it."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(source, "", None, f"cannot read the file: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ScenarioError(source, "", None, "not UTF-8 text") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            raw = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ScenarioError(source, "", None, f"not valid YAML: {exc}".replace("\n", " ")) from None
    else:
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ScenarioError(
                source, "", None, f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
            ) from None
    return parse_scenario(raw, source)


def save_scenario(scenario: Scenario, path: str | Path) -> None:
    """Write a scenario as JSON, atomically (a temporary file renamed into place)."""
    from hotstick.core.io import atomic_write_text

    atomic_write_text(Path(path), json.dumps(scenario.to_dict(), indent=1) + "\n")
