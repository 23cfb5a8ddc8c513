"""Parametric studies: a base scene, axes of scene keys, and the points they expand to.

A study file (TOML) names a base scene and the settings to vary::

    [study]
    title = "Snap thresholds over eccentricity and thickness"
    scene = "scenes/eccentric_dome.toml"     # relative to the study file
    combine = "product"                       # or "zip" (axes of equal length, side by side)
    ranks_per_point = 1                       # MPI ranks per point (--ranks-per-point)

    [study.set]                               # fixed overrides for every point
    "outputs.frames" = false

    [study.derived]                           # per-point expressions of other settings
    "mesh.size" = "min(0.5, 2.5 * geometry.t)"

    [axes]                                    # scene keys: a list or a range
    "geometry.s" = {start = 0.0, stop = 3.0, num = 7}
    "geometry.t" = [0.15, 0.2, 0.3, 0.4]

Every point is the base scene with ``set``, the axis values and then ``derived`` applied. A
point is named by a hash of its resolved scene, so the same scene always maps to the same
folder (and a finished one is never run twice). Points whose scene fails validation are kept
as ``invalid`` with the validation message: a map shows where the parameter space ends.
"""

from __future__ import annotations

import ast
import hashlib
import itertools
import json
import math
import operator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.config import (
    OPTIONAL_SETTINGS,
    SettingsError,
    apply_overrides,
    check_choice,
    check_keys,
    check_range,
    load_toml,
)

STUDY_KEYS = [
    "title", "scene", "combine", "ranks_per_point", "qois", "set", "derived", "refine",
]  # fmt: skip
REFINE_KEYS = ["when", "set", "min_stretch"]
RANGE_KEYS = {"start", "stop", "num", "step"}

# QoIs collected besides the primary device's (workbench.actuator.QOI_KEYS): the pressure-
# controlled thresholds (a snap-back pressure below zero means the everted dome stays everted
# at zero pressure: bistable).
EXTRA_QOIS = ["pressure:snap_through_pressure_mbar", "pressure:snap_back_pressure_mbar"]


def default_qois() -> list[str]:
    """Every QoI of the primary device, then the pressure-controlled thresholds."""
    from workbench.actuator import QOI_KEYS

    return [*QOI_KEYS, *EXTRA_QOIS]


def qoi_variable(qoi: str) -> str:
    """Name of a QoI in ``study.nc``: ``"pressure:snap_back..."`` -> ``"pressure_control_..."``."""
    device, sep, key = qoi.partition(":")
    return f"{device}_control_{key}" if sep else qoi


def flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; a range table (start/stop/num/step) is a leaf."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and not (value and set(value) <= RANGE_KEYS):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def get_setting(scene: dict, dotted: str) -> Any:
    """The value at a dotted key of a scene (SettingsError naming the key if it is missing)."""
    node: Any = scene
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise SettingsError(f"unknown setting {dotted!r}: the base scene has no such key")
        node = node[part]
    return node


def setting_type(scene: dict, dotted: str) -> type:
    """The type of the values a study may give a setting (its axes, derived and refined keys).

    That of the scene's value, or, where the scene omits it, an optional setting's
    (:data:`workbench.config.OPTIONAL_SETTINGS`).

    Raises:
        SettingsError: The key is neither in the scene nor an optional setting (named).
    """
    try:
        return type(get_setting(scene, dotted))
    except SettingsError:
        if dotted in OPTIONAL_SETTINGS:
            return OPTIONAL_SETTINGS[dotted]
        raise


def is_number(value: Any) -> bool:
    """True for int/float values (booleans are not numbers here)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def axis_values(name: str, spec: Any) -> list[float]:
    """The values of one axis: a list of numbers, ``{start, stop, num}`` or ``{start, stop, step}``.

    Raises:
        SettingsError: Empty axis, non-numbers, or a malformed range (the axis is named).
    """
    where = f"axes.{name}"
    if isinstance(spec, dict):
        unknown = set(spec) - RANGE_KEYS
        if unknown or not {"start", "stop"} <= set(spec) or ("num" in spec) == ("step" in spec):
            raise SettingsError(
                f"{where}: a range is {{start, stop, num}} or {{start, stop, step}}, got {spec}"
            )
        start = check_range(f"{where}.start", spec["start"])
        stop = check_range(f"{where}.stop", spec["stop"])
        if stop < start:
            raise SettingsError(f"{where}: stop = {stop} is below start = {start}")
        if "num" in spec:
            num = spec["num"]
            if not isinstance(num, int) or isinstance(num, bool) or num < 1:
                raise SettingsError(f"{where}.num = {num!r} must be an integer >= 1 (empty axis)")
            if num == 1:
                return [start]
            return [start + (stop - start) * i / (num - 1) for i in range(num)]
        step = check_range(f"{where}.step", spec["step"], 0.0, None, low_open=True)
        count = int(math.floor((stop - start) / step + 1e-9)) + 1
        return [start + i * step for i in range(count)]
    if not isinstance(spec, list):
        raise SettingsError(f"{where} must be a list of numbers or a range table, got {spec!r}")
    if not spec:
        raise SettingsError(f"{where} is empty: give at least one value")
    for v in spec:
        if not is_number(v):
            raise SettingsError(f"{where}: {v!r} is not a number")
    return [float(v) for v in spec]


# -- derived settings: a small, safe arithmetic language over the scene's numeric keys ----------

_BINARY = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_FUNCTIONS = {"min": min, "max": max, "abs": abs, "sqrt": math.sqrt, "round": round}


def _dotted_name(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted_name(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def evaluate_expression(text: str, scene: dict, name: str) -> float:
    """Evaluate ``text`` (numbers, + - * / **, min/max/abs/sqrt/round, dotted scene keys).

    Args:
        text: The expression, e.g. ``"min(0.5, 2.5 * geometry.t)"``.
        scene: The point's scene (keys are read from it).
        name: The derived key (for messages).
    """
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise SettingsError(f"study.derived.{name}: cannot parse {text!r} ({exc.msg})") from exc

    def ev(node: ast.AST) -> float:
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and is_number(node.value):
            return float(node.value)
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
            value = ev(node.operand)
            return -value if isinstance(node.op, ast.USub) else value
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in _FUNCTIONS
            and not node.keywords
        ):
            return float(_FUNCTIONS[node.func.id](*[ev(a) for a in node.args]))
        dotted = _dotted_name(node)
        if dotted is not None:
            try:
                value = get_setting(scene, dotted)
            except SettingsError as exc:
                raise SettingsError(f"study.derived.{name}: {exc}") from exc
            if not is_number(value):
                raise SettingsError(f"study.derived.{name}: {dotted} = {value!r} is not a number")
            return float(value)
        raise SettingsError(
            f"study.derived.{name}: {ast.unparse(node)!r} is not allowed (numbers, + - * / **, "
            f"{sorted(_FUNCTIONS)} and scene keys only)"
        )

    return ev(tree)


# -- the study --------------------------------------------------------------------------------


def scene_hash(scene: dict) -> str:
    """12 hex digits naming a resolved scene (canonical JSON, sorted keys)."""
    text = json.dumps(scene, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


@dataclass
class StudyPoint:
    """One point of a study.

    Attributes:
        index: Position in the expansion order.
        values: ``{axis key: value}``.
        scene: The resolved scene dict.
        point_id: Hash of the resolved scene (its folder name).
        invalid: Validation message, or None if the scene is valid.
        estimated_cost_s: Rough wall time on one rank (s).
        refined_scene: The scene of the point's second attempt (``[study.refine]``), or None.
    """

    index: int
    values: dict[str, float | int]
    scene: dict
    point_id: str
    invalid: str | None = None
    estimated_cost_s: float = float("nan")
    refined_scene: dict | None = None


@dataclass
class Study:
    """A parsed, validated study definition.

    Attributes:
        path: The study file.
        title: Free text.
        scene_path: The base scene file.
        base_scene: The base scene with ``set`` applied.
        axes: ``{dotted key: [values]}`` in file order.
        combine: ``"product"`` or ``"zip"``.
        ranks_per_point: MPI ranks that solve one point together.
        qois: QoIs to collect (``"key"`` for the primary device, ``"device:key"`` otherwise).
        derived: ``{dotted key: expression}``.
        refine: ``{dotted key: value}`` of a failed point's second attempt (empty: none).
        refine_when: The second attempt is made when the failure reason contains one of these.
        refine_min_stretch: ... and when the shell's smallest principal stretch at the failed
            attempt's last good state is at least this (None: whatever it is).
        definition: The raw study table (stored in ``study.nc``).
    """

    path: Path
    title: str
    scene_path: Path
    base_scene: dict
    axes: dict[str, list[float]]
    combine: str = "product"
    ranks_per_point: int = 1
    qois: list[str] = field(default_factory=default_qois)
    derived: dict[str, str] = field(default_factory=dict)
    refine: dict[str, Any] = field(default_factory=dict)
    refine_when: list[str] = field(default_factory=list)
    refine_min_stretch: float | None = None
    definition: dict = field(default_factory=dict)

    def refines(self, reason: str, stretch: float | None = None) -> bool:
        """Whether a point that failed for ``reason`` gets its refined second attempt.

        ``stretch`` is the shell's smallest principal stretch at the failed attempt's last
        good state (None: not known, e.g. no state was solved).
        """
        return self.refine_reason_matches(reason) and self.too_compressed_note(stretch) is None

    def refine_reason_matches(self, reason: str) -> bool:
        """Whether ``reason`` is one the study refines (``when``), whatever the stretch."""
        return bool(self.refine) and any(pattern in reason for pattern in self.refine_when)

    def too_compressed_note(self, stretch: float | None) -> str | None:
        """Why a failure compressed to ``stretch`` is not refined (None: it may be)."""
        bound = self.refine_min_stretch
        if bound is None or stretch is None or not math.isfinite(stretch) or stretch >= bound:
            return None
        from workbench.actuator import CREASE_STRETCH

        return (
            f"not refined: the shell's smallest principal stretch at the last good state, "
            f"{stretch:.3f}, is below study.refine.min_stretch = {bound:g} (the plane-strain "
            f"crease threshold of a neo-Hookean surface: {CREASE_STRETCH})"
        )

    @property
    def shape(self) -> tuple[int, ...]:
        """Grid shape (product) or ``(n_points,)`` (zip)."""
        if self.combine == "zip":
            return (len(next(iter(self.axes.values()))),)
        return tuple(len(v) for v in self.axes.values())

    def points(self) -> list[StudyPoint]:
        """Expand the axes into points (validated; invalid ones keep their reason)."""
        from workbench.commands.run import SCENE_RUNNERS

        keys = list(self.axes)
        if self.combine == "zip":
            combos = list(zip(*self.axes.values(), strict=True))
        else:
            combos = list(itertools.product(*self.axes.values()))
        points = []
        for index, combo in enumerate(combos):
            values = dict(zip(keys, combo, strict=True))
            scene = apply_overrides(self.base_scene, values)
            for name, text in self.derived.items():
                scene = apply_overrides(scene, {name: evaluate_expression(text, scene, name)})
            invalid, refined = None, None
            try:
                validate_scene(scene)
            except SettingsError as exc:
                invalid = str(exc)
            if self.refine and invalid is None:
                refined = apply_overrides(scene, self.refine)
                try:
                    validate_scene(refined)
                except SettingsError as exc:
                    raise SettingsError(f"study.refine at {values}: {exc}") from exc
            kind = scene.get("scene", {}).get("kind")
            if kind not in SCENE_RUNNERS:
                invalid = f"scene.kind = {kind!r} is not one of {sorted(SCENE_RUNNERS)}"
            points.append(
                StudyPoint(
                    index=index,
                    values=values,
                    scene=scene,
                    point_id=scene_hash(scene),
                    invalid=invalid,
                    estimated_cost_s=estimate_cost(scene),
                    refined_scene=refined,
                )
            )
        return points


def validate_scene(scene: dict) -> None:
    """Validate a point's scene as ``workbench run`` would (before any meshing)."""
    if scene.get("scene", {}).get("kind") == "actuator":
        from workbench.actuator import ActuatorSettings

        ActuatorSettings.from_scene(scene)


# Cost model of one actuator point on one rank: wall time ~ C cells^q x the model's factor,
# cells of the half model ~ 9.5 (D / size)^2 (measured: D = 10, size 0.5 -> 3797 cells; 0.4 ->
# 5581; 0.35 -> 7191; 0.3 -> 9486: the estimate is 6-8 % high below 0.5). C is calibrated on
# the finished points of a sweep (see workbench.sweep); this default is the reference scene's
# volume cycle with the solid at size 0.5, one rank beside another (as two groups of a sweep
# run), the mirror probe off: session 30 (fold_approach 0.5), 99.4 s (size 0.4 147.7 s, 0.35
# 210.0 s, run in the same quarter-hour: with the estimated cells q = 1 predicts them -1 % and
# -10 %; two more runs at 0.5 took 81.7 and 84.0 s, this machine's spread; session 20: 202.9,
# 324.4, 440.0 s). The shell's cycle takes 0.36 of the solid's at size 0.5 (36.4 s beside the
# solid's; session 20: 72.4 s); the mirror probe (its LDL^T at every second state) adds 12 %
# (94.2 against 84.0 s, the two run side by side; 20 % before its stride).
COST_PER_CELL_POWER = 1.0
DEFAULT_COST_COEFFICIENT = 99.4 / 3797.0**COST_PER_CELL_POWER
SHELL_COST_FACTOR = 0.36
MIRROR_PROBE_COST_FACTOR = 1.12


def cost_model(scene: dict) -> float:
    """Relative cost of a point (estimated cells ** q x the model's factor), for the ETA."""
    geometry, mesh = scene.get("geometry", {}), scene.get("mesh", {})
    model = scene.get("model", {})
    diameter, size = float(geometry.get("D", 10.0)), float(mesh.get("size", 0.5))
    cells = 9.5 * (diameter / size) ** 2
    full = model.get("variant", "half") == "full"
    if full:
        cells *= 2.0
    cost = cells**COST_PER_CELL_POWER
    if model.get("formulation") == "shell":
        cost *= SHELL_COST_FACTOR
    if not full and scene.get("stability", {}).get("mirror", True) is not False:
        cost *= MIRROR_PROBE_COST_FACTOR
    return cost


def estimate_cost(scene: dict, coefficient: float = DEFAULT_COST_COEFFICIENT) -> float:
    """Estimated wall time of a point on one rank (s)."""
    return coefficient * cost_model(scene)


def load_study(path: str | Path, overrides: dict[str, Any] | None = None) -> Study:
    """Read and validate a study file.

    Args:
        path: The study TOML.
        overrides: ``--set`` overrides applied to the base scene (before the axes).

    Raises:
        SettingsError: Unknown keys, empty or non-numeric axes, axes on keys the scene does not
            have or that are not numbers, unequal zip axes, bad derived expressions.
    """
    from workbench.commands.run import load_scene

    path = Path(path)
    raw = load_toml(path)
    check_keys("<study file>", raw, ["study", "axes"])
    table = raw.get("study", {})
    check_keys("study", table, STUDY_KEYS)
    if "scene" not in table:
        raise SettingsError(f"{path}: [study] scene = '...' (the base scene file) is required")
    scene_path = (path.parent / table["scene"]).resolve()
    base = load_scene(scene_path)
    fixed = {**flatten(table.get("set", {})), **(overrides or {})}
    try:
        base = apply_overrides(base, fixed)
    except SettingsError as exc:
        raise SettingsError(f"study.set: {exc}") from exc
    combine = check_choice("study.combine", table.get("combine", "product"), ("product", "zip"))
    ranks = table.get("ranks_per_point", 1)
    if not isinstance(ranks, int) or isinstance(ranks, bool) or ranks < 1:
        raise SettingsError(f"study.ranks_per_point = {ranks!r} must be an integer >= 1")
    axes_table = flatten(raw.get("axes", {}))
    if not axes_table:
        raise SettingsError(f"{path}: [axes] is empty: give at least one scene key to vary")
    axes = {}
    for key, spec in axes_table.items():
        kind = setting_type(base, key)
        if kind not in (int, float):
            raise SettingsError(
                f"axes.{key}: {key} takes {kind.__name__} values, not numbers; only numeric "
                "settings can be swept"
            )
        values = axis_values(key, spec)
        if kind is int:  # an integer setting (e.g. an iteration count)
            bad = [v for v in values if not float(v).is_integer()]
            if bad:
                raise SettingsError(f"axes.{key}: {bad} are not integers, as {key} must be")
            values = [int(v) for v in values]
        axes[key] = values
    if combine == "zip" and len({len(v) for v in axes.values()}) > 1:
        lengths = {k: len(v) for k, v in axes.items()}
        raise SettingsError(f"study.combine = 'zip' needs axes of equal length, got {lengths}")
    derived = flatten(table.get("derived", {}))
    for key, text in derived.items():
        setting_type(base, key)
        if key in axes:
            raise SettingsError(f"study.derived.{key}: the key is also an axis")
        if not isinstance(text, str):
            raise SettingsError(f"study.derived.{key} must be an expression string")
        evaluate_expression(text, base, key)
    refine, refine_when, refine_min_stretch = _refine_table(table.get("refine", {}), base)
    qois = table.get("qois", default_qois())
    from workbench.actuator import QOI_KEYS

    for q in qois:
        device, _, key = q.rpartition(":")
        if key not in QOI_KEYS or device not in ("", "pressure", "volume", "gas"):
            raise SettingsError(
                f"study.qois: {q!r} is not a QoI; known: {list(QOI_KEYS)}, optionally prefixed "
                "by a device ('pressure:', 'volume:', 'gas:')"
            )
    return Study(
        path=path,
        title=str(table.get("title", path.stem)),
        scene_path=scene_path,
        base_scene=base,
        axes=axes,
        combine=combine,
        ranks_per_point=ranks,
        qois=list(qois),
        derived=derived,
        refine=refine,
        refine_when=refine_when,
        refine_min_stretch=refine_min_stretch,
        definition=raw,
    )


def _refine_table(table: dict, base: dict) -> tuple[dict[str, Any], list[str], float | None]:
    """``[study.refine]``: the settings of a failed point's second attempt, and when to make it.

    ``set`` is a table of scene settings (keys the scene has), ``when`` a list of texts, one of
    which the failure reason must contain (default ``[""]``: every failure), ``min_stretch``
    (optional, in (0, 1]) the smallest principal stretch of the shell at the failed attempt's
    last good state below which it is not refined.
    """
    if not table:
        return {}, [], None
    check_keys("study.refine", table, REFINE_KEYS)
    settings = flatten(table.get("set", {}))
    if not settings:
        raise SettingsError("study.refine.set is empty: give the settings of the second attempt")
    for key in settings:
        try:
            setting_type(base, key)
        except SettingsError as exc:
            raise SettingsError(f"study.refine.set: {exc}") from exc
    when = table.get("when", [""])
    if not isinstance(when, list) or not all(isinstance(w, str) for w in when) or not when:
        raise SettingsError(
            f"study.refine.when = {when!r} must be a non-empty list of texts (parts of a "
            "failure reason, e.g. 'did not land')"
        )
    min_stretch = table.get("min_stretch")
    if min_stretch is not None:
        min_stretch = check_range("study.refine.min_stretch", min_stretch, 0.0, 1.0, low_open=True)
    return settings, list(when), min_stretch
