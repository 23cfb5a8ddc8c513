"""Lumped pneumatic network of the four-leg robot with snapping actuators (issue 4).

Units: mm, MPa (gauge unless "absolute"; 1 mbar = 1e-4 MPa), s, tonnes; volumes mm^3, mass
flows t/s, hydraulic resistances MPa s/mm^3, energies mJ (= MPa mm^3).

Modules:

* :mod:`~workbench.network.law`: the hysteretic multi-branch p-V law (CSV / netCDF / traced path);
* :mod:`~workbench.network.dome_law`: the default analytic dome law (``studies/laws``);
* :mod:`~workbench.network.channels`: laminar resistances, compressible flow law;
* :mod:`~workbench.network.settings`: scene tables, validation;
* :mod:`~workbench.network.drive`: supply waveforms;
* :mod:`~workbench.network.simulate`: event-driven stiff integration;
* :mod:`~workbench.network.analysis`: gait statistics, cut-off search;
* :mod:`~workbench.network.scene`: ``run_scene`` for ``[scene] kind = "robot_network"``.
"""

from workbench.network.analysis import find_cutoff, run_statistics
from workbench.network.law import (
    LawError,
    PVLaw,
    law_from_path,
    linear_law,
    read_law,
    stable_branches_from_path,
)
from workbench.network.settings import Network, parse_network
from workbench.network.simulate import RunResult, simulate

__all__ = [
    "LawError",
    "Network",
    "PVLaw",
    "RunResult",
    "find_cutoff",
    "law_from_path",
    "linear_law",
    "parse_network",
    "read_law",
    "run_statistics",
    "simulate",
    "stable_branches_from_path",
]
