"""Settings of the pneumatic network scene: parsing and validation of the scene tables.

Units: mm, MPa (gauge unless called absolute), s, tonnes; 1 mbar = 1e-4 MPa; volumes mm^3;
hydraulic resistances MPa s/mm^3; viscosity MPa s; gas constant given in J/(kg K) and converted
to mm^2/(s^2 K) (x 1e6) internally.

Scene tables (every key optional unless stated; defaults in :data:`DEFAULTS`):

* ``[gas]`` temperature (K), gas_constant (J/(kg K)), viscosity (MPa s), p_atm (MPa, absolute),
  linearised (bool: linearise storage and flow about atmospheric pressure, for exact RC tests).
* ``[law]`` kind = "file" (file = CSV or netCDF, see :mod:`workbench.network.law`) or "linear"
  (v0 mm^3, compliance mm^3/MPa); volume_scale, volume_offset (mm^3) applied to the file's
  volumes; fold_tolerance (MPa) for traced paths; pressure_var, volume_var for netCDF.
* ``[nodes.NAME]`` (at least one) actuators (count of identical actuators in the chamber),
  dead_volume (mm^3), initial_pressure (MPa), initial_branch (a branch name of the law), and an
  optional ``[nodes.NAME.law]`` table overriding ``[law]`` for this node.
* ``[edges.NAME]`` (at least one) from, to (node names or the terminals "supply" and
  "atmosphere"); shape = "circular" (diameter) or "rectangular" (width, height); length; or an
  explicit resistance (MPa s/mm^3); loss_coefficient K (entrance/exit loss, default 0 = laminar).
* ``[drive]`` waveform = "ramp" | "square" | "sine" | "step"; amplitude, offset (MPa gauge);
  frequency (Hz, a number or a list = a sweep); symmetry (ramp: rising fraction of the period,
  1 = sawtooth, 0.5 = triangle); cycles, settle_cycles; lag (s, first-order regulator lag,
  0 = ideal source).
* ``[solver]`` method (Radau, BDF, LSODA), rtol, atol_pressure (MPa), atol_volume (mm^3).
* ``[outputs]`` hind, front (node lists of the two groups); samples_per_cycle; plots;
  plot_cycles; cutoff (search the front group's cut-off frequency); cutoff_fraction;
  cutoff_max_frequency; cutoff_rtol; sensitivity (re-run the cut-off search for the
  ``[[outputs.variants]]``: label, scale = {dotted key = factor}, set = {dotted key = value}).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.config import SettingsError, check_choice, check_keys, check_range
from workbench.network.channels import channel_geometry
from workbench.network.law import PVLaw, linear_law, read_law

TERMINALS = ("supply", "atmosphere")
REPO_ROOT = Path(__file__).resolve().parents[2]

DEFAULTS: dict[str, dict[str, Any]] = {
    "gas": {
        "temperature": 293.15,
        "gas_constant": 287.0,
        "viscosity": 1.81e-11,
        "p_atm": 0.101325,
        "linearised": False,
    },
    "law": {
        "kind": "file",
        "file": "studies/laws/dome_analytic.csv",
        "volume_scale": 1.0,
        "volume_offset": 0.0,
        "fold_tolerance": 0.0,
        "pressure_var": "pressure",
        "volume_var": "cavity_volume",
        "v0": 100.0,
        "compliance": 1000.0,
    },
    "node": {
        "actuators": 1,
        "dead_volume": 0.0,
        "initial_pressure": 0.0,
        "initial_branch": None,
    },
    "edge": {
        "shape": "circular",
        "loss_coefficient": 0.0,
    },
    "drive": {
        "waveform": "ramp",
        "amplitude": 0.06,
        "offset": 0.0,
        "frequency": 1.0,
        "symmetry": 1.0,
        "cycles": 6,
        "settle_cycles": 2,
        "lag": 0.0,
    },
    "solver": {
        "method": "Radau",
        "rtol": 1.0e-8,
        "atol_pressure": 1.0e-11,
        "atol_volume": 1.0e-8,
    },
    "outputs": {
        "hind": None,
        "front": None,
        "samples_per_cycle": 400,
        "plots": True,
        "plot_cycles": 3,
        "cutoff": True,
        "cutoff_fraction": 0.5,
        "cutoff_max_frequency": 500.0,
        "cutoff_rtol": 0.01,
        "sensitivity": True,
        "variants": [],
    },
}

EDGE_KEYS = [
    "from",
    "to",
    "shape",
    "diameter",
    "width",
    "height",
    "length",
    "resistance",
    "loss_coefficient",
]


@dataclass
class Gas:
    """Air as an isothermal ideal gas (K, J/(kg K), MPa s, MPa)."""

    temperature: float = 293.15
    gas_constant: float = 287.0
    viscosity: float = 1.81e-11
    p_atm: float = 0.101325
    linearised: bool = False

    @property
    def rt(self) -> float:
        """R_air T in mm^2/s^2 (so that p V = m R T holds in MPa, mm^3, t)."""
        return self.gas_constant * 1.0e6 * self.temperature

    def density(self, p_abs: float) -> float:
        """Density (t/mm^3) at absolute pressure ``p_abs`` (MPa)."""
        return p_abs / self.rt


@dataclass
class Node:
    """A chamber: ``actuators`` identical actuators sharing one pressure, plus a dead volume."""

    name: str
    actuators: int
    dead_volume: float
    law: PVLaw | None
    initial_pressure: float = 0.0
    initial_branch: int = 0


@dataclass
class Edge:
    """A resistive connection from ``a`` to ``b`` (node names or terminals)."""

    name: str
    a: str
    b: str
    resistance: float
    loss_coefficient: float = 0.0
    area: float | None = None
    hydraulic_diameter: float | None = None
    shape: str = "circular"


@dataclass
class Drive:
    """Supply pressure waveform (gauge MPa, Hz, s)."""

    waveform: str = "ramp"
    amplitude: float = 0.06
    offset: float = 0.0
    frequencies: list[float] = field(default_factory=lambda: [1.0])
    symmetry: float = 1.0
    cycles: int = 6
    settle_cycles: int = 2
    lag: float = 0.0


@dataclass
class Solver:
    """Integrator settings."""

    method: str = "Radau"
    rtol: float = 1.0e-8
    atol_pressure: float = 1.0e-11
    atol_volume: float = 1.0e-8


@dataclass
class Outputs:
    """What to analyse and write."""

    hind: list[str]
    front: list[str]
    samples_per_cycle: int = 400
    plots: bool = True
    plot_cycles: int = 3
    cutoff: bool = True
    cutoff_fraction: float = 0.5
    cutoff_max_frequency: float = 500.0
    cutoff_rtol: float = 0.01
    sensitivity: bool = True
    variants: list[dict] = field(default_factory=list)


@dataclass
class Network:
    """A validated network scene (see the module docstring)."""

    gas: Gas
    nodes: list[Node]
    edges: list[Edge]
    drive: Drive
    solver: Solver
    outputs: Outputs
    resolved: dict = field(default_factory=dict)

    def node_index(self) -> dict[str, int]:
        """Node name -> index in :attr:`nodes`."""
        return {n.name: i for i, n in enumerate(self.nodes)}


def resolve_path(path: str | Path) -> Path:
    """A law file path: absolute, else relative to the working directory, else to the repo."""
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    alt = REPO_ROOT / p
    return alt if alt.exists() else p


def _merged(table: Any, defaults: dict, name: str) -> dict:
    if table is None:
        table = {}
    if not isinstance(table, dict):
        raise SettingsError(f"[{name}] must be a table, got {table!r}")
    out = copy.deepcopy(defaults)
    out.update(table)
    return out


def _bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise SettingsError(f"{name} must be true or false, got {value!r}")
    return value


def _int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise SettingsError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


_LAW_CACHE: dict[tuple, PVLaw] = {}


def build_law(table: dict, name: str) -> PVLaw:
    """Build the p-V law of a ``[law]`` table (merged with defaults)."""
    check_keys(name, table, list(DEFAULTS["law"]))
    kind = check_choice(f"{name}.kind", table["kind"], ["file", "linear"])
    scale = check_range(f"{name}.volume_scale", table["volume_scale"], 0.0, low_open=True)
    offset = check_range(f"{name}.volume_offset", table["volume_offset"])
    if kind == "linear":
        v0 = check_range(f"{name}.v0", table["v0"], 0.0)
        c = check_range(f"{name}.compliance", table["compliance"], 0.0, low_open=True)
        return linear_law(v0 * scale + offset, c * scale, source=f"{name} (linear)")
    if not isinstance(table["file"], str):
        raise SettingsError(f"{name}.file must be a path string, got {table['file']!r}")
    path = resolve_path(table["file"])
    tol = check_range(f"{name}.fold_tolerance", table["fold_tolerance"], 0.0)
    key = (
        str(path.resolve()) if path.exists() else str(path),
        tol,
        table["pressure_var"],
        table["volume_var"],
    )
    if key not in _LAW_CACHE or not path.exists():
        if path.suffix.lower() == ".csv":
            law = read_law(path, fold_tolerance=tol)
        else:
            law = read_law(
                path,
                fold_tolerance=tol,
                pressure_var=table["pressure_var"],
                volume_var=table["volume_var"],
            )
        _LAW_CACHE[key] = law
    law = _LAW_CACHE[key]
    return law if (scale == 1.0 and offset == 0.0) else law.scaled(scale, offset)


def parse_network(scene: dict) -> Network:
    """Validate a scene dict (after overrides) and build the :class:`Network`.

    Raises:
        SettingsError: naming the offending table, key, node, edge or law file.
    """
    known_top = ["scene", "gas", "law", "nodes", "edges", "drive", "solver", "outputs"]
    check_keys("robot_network scene", scene, known_top)
    resolved: dict[str, Any] = {"scene": dict(scene.get("scene", {}))}

    g = _merged(scene.get("gas"), DEFAULTS["gas"], "gas")
    check_keys("gas", g, list(DEFAULTS["gas"]))
    gas = Gas(
        temperature=check_range("gas.temperature", g["temperature"], 0.0, low_open=True),
        gas_constant=check_range("gas.gas_constant", g["gas_constant"], 0.0, low_open=True),
        viscosity=check_range("gas.viscosity", g["viscosity"], 0.0, low_open=True),
        p_atm=check_range("gas.p_atm", g["p_atm"], 0.0, low_open=True),
        linearised=_bool("gas.linearised", g["linearised"]),
    )
    resolved["gas"] = g

    law_table = _merged(scene.get("law"), DEFAULTS["law"], "law")
    resolved["law"] = law_table
    default_law: PVLaw | None = None

    nodes_in = scene.get("nodes")
    if not isinstance(nodes_in, dict) or not nodes_in:
        raise SettingsError("the network has no nodes: add at least one [nodes.NAME] table")
    nodes: list[Node] = []
    resolved["nodes"] = {}
    for name, tbl in nodes_in.items():
        where = f"nodes.{name}"
        if name in TERMINALS:
            raise SettingsError(f"[{where}]: {name!r} is a reserved terminal name {TERMINALS}")
        if not isinstance(tbl, dict):
            raise SettingsError(f"[{where}] must be a table, got {tbl!r}")
        t = _merged(tbl, DEFAULTS["node"], where)
        check_keys(where, t, list(DEFAULTS["node"]) + ["law"])
        n_act = _int(f"{where}.actuators", t["actuators"], 0)
        dead = check_range(f"{where}.dead_volume", t["dead_volume"], 0.0)
        p0 = check_range(
            f"{where}.initial_pressure", t["initial_pressure"], -gas.p_atm, low_open=True
        )
        law = None
        if n_act > 0:
            if "law" in t:
                law = build_law(_merged(t["law"], law_table, f"{where}.law"), f"{where}.law")
            else:
                if default_law is None:
                    default_law = build_law(law_table, "law")
                law = default_law
        elif dead <= 0:
            raise SettingsError(f"[{where}]: a node without actuators needs dead_volume > 0")
        branch = 0
        if t["initial_branch"] is not None:
            names = law.names if law else ["rest"]
            branch = names.index(
                check_choice(f"{where}.initial_branch", t["initial_branch"], names)
            )
        if law is not None and not (law.p_lo[branch] <= p0 <= law.p_hi[branch]):
            raise SettingsError(
                f"{where}.initial_pressure = {p0} MPa is outside branch "
                f"{law.names[branch]!r} [{law.p_lo[branch]}, {law.p_hi[branch]}]"
            )
        nodes.append(Node(name, n_act, dead, law, p0, branch))
        resolved["nodes"][name] = {k: v for k, v in t.items()}

    node_names = [n.name for n in nodes]
    edges_in = scene.get("edges")
    if not isinstance(edges_in, dict) or not edges_in:
        raise SettingsError("the network has no edges: add at least one [edges.NAME] table")
    edges: list[Edge] = []
    resolved["edges"] = {}
    for name, tbl in edges_in.items():
        where = f"edges.{name}"
        if not isinstance(tbl, dict):
            raise SettingsError(f"[{where}] must be a table, got {tbl!r}")
        t = _merged(tbl, DEFAULTS["edge"], where)
        check_keys(where, t, EDGE_KEYS)
        ends = []
        for key in ("from", "to"):
            if key not in t:
                raise SettingsError(f"[{where}]: missing {key!r} (a node name or {TERMINALS})")
            end = t[key]
            if end not in node_names and end not in TERMINALS:
                raise SettingsError(
                    f"[{where}]: {key} = {end!r} is not a node of the network; "
                    f"nodes: {node_names}, terminals: {list(TERMINALS)}"
                )
            ends.append(end)
        if ends[0] == ends[1]:
            raise SettingsError(f"[{where}]: connects {ends[0]!r} to itself")
        if ends[0] in TERMINALS and ends[1] in TERMINALS:
            raise SettingsError(f"[{where}]: connects two terminals {ends}; one end must be a node")
        geo = channel_geometry(t, gas.viscosity, where)
        k = check_range(f"{where}.loss_coefficient", t["loss_coefficient"], 0.0)
        if k > 0 and geo["area"] is None:
            raise SettingsError(f"[{where}]: loss_coefficient needs a geometry (diameter)")
        if k > 0 and gas.linearised:
            raise SettingsError(f"[{where}]: loss_coefficient > 0 is not linear; gas.linearised")
        edges.append(
            Edge(
                name,
                ends[0],
                ends[1],
                geo["resistance"],
                k,
                geo["area"],
                geo["hydraulic_diameter"],
                geo["shape"],
            )
        )
        resolved["edges"][name] = dict(t) | {"resistance_MPa_s_per_mm3": geo["resistance"]}

    # connectivity: every node reachable from the supply
    if not any("supply" in (e.a, e.b) for e in edges):
        raise SettingsError("no edge connects to the 'supply' terminal: the network is not driven")
    reach = {"supply"}
    changed = True
    while changed:
        changed = False
        for e in edges:
            if (e.a in reach) != (e.b in reach) and "atmosphere" not in (e.a, e.b):
                reach |= {e.a, e.b}
                changed = True
    for n in node_names:
        if n not in reach:
            raise SettingsError(f"node {n!r} is not connected to the supply through the edges")

    d = _merged(scene.get("drive"), DEFAULTS["drive"], "drive")
    check_keys("drive", d, list(DEFAULTS["drive"]))
    wf = check_choice("drive.waveform", d["waveform"], ["ramp", "square", "sine", "step"])
    amp = check_range("drive.amplitude", d["amplitude"], 0.0)
    off = check_range("drive.offset", d["offset"])
    if off - amp <= -gas.p_atm:
        raise SettingsError(
            f"drive: offset - amplitude = {off - amp} MPa reaches vacuum (-p_atm = {-gas.p_atm})"
        )
    freqs = d["frequency"] if isinstance(d["frequency"], list) else [d["frequency"]]
    if not freqs:
        raise SettingsError("drive.frequency: empty list")
    freqs = [
        check_range(f"drive.frequency[{i}]", f, 0.0, 1.0e5, low_open=True)
        for i, f in enumerate(freqs)
    ]
    cycles = _int("drive.cycles", d["cycles"], 1)
    settle = _int("drive.settle_cycles", d["settle_cycles"], 0)
    if settle >= cycles:
        raise SettingsError(f"drive.settle_cycles = {settle} must be < drive.cycles = {cycles}")
    drive = Drive(
        waveform=wf,
        amplitude=amp,
        offset=off,
        frequencies=freqs,
        symmetry=check_range("drive.symmetry", d["symmetry"], 0.0, 1.0, low_open=True),
        cycles=cycles,
        settle_cycles=settle,
        lag=check_range("drive.lag", d["lag"], 0.0),
    )
    resolved["drive"] = d

    s = _merged(scene.get("solver"), DEFAULTS["solver"], "solver")
    check_keys("solver", s, list(DEFAULTS["solver"]))
    solver = Solver(
        method=check_choice("solver.method", s["method"], ["Radau", "BDF", "LSODA"]),
        rtol=check_range("solver.rtol", s["rtol"], 1e-13, 1e-2),
        atol_pressure=check_range("solver.atol_pressure", s["atol_pressure"], 0.0, low_open=True),
        atol_volume=check_range("solver.atol_volume", s["atol_volume"], 0.0, low_open=True),
    )
    resolved["solver"] = s

    o = _merged(scene.get("outputs"), DEFAULTS["outputs"], "outputs")
    check_keys("outputs", o, list(DEFAULTS["outputs"]))
    groups = {}
    for grp in ("hind", "front"):
        members = o[grp]
        if members is None:
            members = [grp] if grp in node_names else []
        if isinstance(members, str):
            members = [members]
        for m in members:
            if m not in node_names:
                raise SettingsError(f"outputs.{grp}: {m!r} is not a node; nodes: {node_names}")
        groups[grp] = list(members)
        o[grp] = list(members)
    variants = o["variants"]
    if not isinstance(variants, list):
        raise SettingsError("outputs.variants must be an array of tables [[outputs.variants]]")
    for i, v in enumerate(variants):
        if not isinstance(v, dict):
            raise SettingsError(f"outputs.variants[{i}] must be a table")
        check_keys(f"outputs.variants[{i}]", v, ["label", "scale", "set"])
        for key in ("scale", "set"):
            if not isinstance(v.get(key, {}), dict):
                raise SettingsError(f"outputs.variants[{i}].{key} must be a table")
        for dotted, fac in v.get("scale", {}).items():
            check_range(f"outputs.variants[{i}].scale.{dotted}", fac, 0.0, low_open=True)
    outputs = Outputs(
        hind=groups["hind"],
        front=groups["front"],
        samples_per_cycle=_int("outputs.samples_per_cycle", o["samples_per_cycle"], 16),
        plots=_bool("outputs.plots", o["plots"]),
        plot_cycles=_int("outputs.plot_cycles", o["plot_cycles"], 1),
        cutoff=_bool("outputs.cutoff", o["cutoff"]),
        cutoff_fraction=check_range(
            "outputs.cutoff_fraction", o["cutoff_fraction"], 0.0, 1.0, low_open=True
        ),
        cutoff_max_frequency=check_range(
            "outputs.cutoff_max_frequency", o["cutoff_max_frequency"], 0.0, low_open=True
        ),
        cutoff_rtol=check_range("outputs.cutoff_rtol", o["cutoff_rtol"], 1e-4, 0.5),
        sensitivity=_bool("outputs.sensitivity", o["sensitivity"]),
        variants=variants,
    )
    resolved["outputs"] = o
    return Network(gas, nodes, edges, drive, solver, outputs, resolved)


def apply_variant(scene: dict, variant: dict) -> dict:
    """A copy of ``scene`` with a sensitivity variant's ``scale`` and ``set`` applied.

    ``scale`` multiplies existing numeric settings (dotted keys); ``set`` assigns values. Keys
    must exist (after defaults for ``scale``), else a SettingsError names them.
    """
    out = copy.deepcopy(scene)
    for dotted, value in list(variant.get("scale", {}).items()) + [
        (k, ("=", v)) for k, v in variant.get("set", {}).items()
    ]:
        parts = dotted.split(".")
        node = out
        for part in parts[:-1]:
            if not isinstance(node, dict) or part not in node:
                raise SettingsError(f"variant {variant.get('label', '?')!r}: no setting {dotted!r}")
            node = node[part]
        last = parts[-1]
        if isinstance(value, tuple):
            node[last] = value[1]
            continue
        if last not in node:
            table = parts[0] if parts[0] in DEFAULTS else None
            default = DEFAULTS.get(table, {}).get(last) if table else None
            if default is None and parts[0] == "nodes":
                default = DEFAULTS["node"].get(last)
            if not isinstance(default, int | float) or isinstance(default, bool):
                raise SettingsError(f"variant {variant.get('label', '?')!r}: no setting {dotted!r}")
            node[last] = default
        cur = node[last]
        if isinstance(cur, bool) or not isinstance(cur, int | float):
            raise SettingsError(f"variant: {dotted!r} = {cur!r} is not a number to scale")
        node[last] = cur * value
    return out


def is_finite(x: float | None) -> bool:
    """True for a finite float (None and NaN are not)."""
    return x is not None and math.isfinite(x)
