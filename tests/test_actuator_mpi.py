"""The device method on 1 rank and on all ranks (run under ``mpirun -n 2`` by ``make test``)."""

import numpy as np
import pytest
from mpi4py import MPI
from test_actuator import DEVICE

from workbench.actuator import ActuatorSettings, summarize, trace
from workbench.commands.run import load_scene


@pytest.mark.mpi
@pytest.mark.skipif(MPI.COMM_WORLD.size == 1, reason="compares 1 rank with N: mpirun -n 2")
def test_device_cycle_agrees_between_one_rank_and_all_ranks():
    # The thick concentric cap's volume-controlled cycle (7.9k dofs): stepping, inertia counts,
    # bisection and the relaxed snap on COMM_WORLD (distributed) and COMM_SELF (each rank
    # alone). Every decision (step cut, stable or not, sigma, landing) is taken on allreduced
    # numbers, so the two runs take the same states: the same snaps, and pressures and work
    # equal to 1e-6 relative (Newton tolerance 1e-10 relative, accumulated over ~60 states).
    settings = ActuatorSettings.from_scene(
        load_scene("studies/scenes/eccentric_dome.toml", [*DEVICE, "outputs.fields=false"])
    )
    runs = [summarize(trace(comm, settings, show_progress=False), settings)
            for comm in (MPI.COMM_WORLD, MPI.COMM_SELF)]  # fmt: skip
    parallel, serial = runs
    assert parallel["ranks"] == MPI.COMM_WORLD.size and serial["ranks"] == 1
    assert parallel["status"] == serial["status"] == "complete"
    assert parallel["steps"] == serial["steps"]
    jumps = [r["devices"]["volume"]["jumps"] for r in runs]
    assert len(jumps[0]) == len(jumps[1]) >= 1
    for a, b in zip(*jumps, strict=True):
        for key in ("from_pressure", "to_pressure", "from_volume", "to_volume"):
            assert a[key] == pytest.approx(b[key], rel=1e-6)
    for key in ("W_in_mJ", "W_out_mJ", "snap_through_pressure_mbar"):
        assert parallel[key] == pytest.approx(serial[key], rel=1e-6)
    # Every rank holds the same (broadcast) summary.
    gathered = MPI.COMM_WORLD.allgather(parallel["W_in_mJ"])
    assert np.ptp(gathered) == 0.0
