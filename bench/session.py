"""What the benchmarks (and the worker tests) do to get a worker on the twin moving: the
twin's ground-truth setup, and Prepare + a plan requested as soon as the headband is tracked.

The twin's tracker delivers its first frame about 30 ms after the twin starts; until then the
worker refuses to plan ("the headband marker is not tracked"), so the plan is asked for again
until it is accepted or ``timeout_s`` passes. Any other refusal is raised at once.
"""

from __future__ import annotations

import time

from control import controller as ctl
from control import ipc
from control.link import CommandRefused, WorkerLink
from sim.experiments import ground_truth_setup
from sim.twin import Twin, TwinParams


def twin_setup(params: TwinParams) -> ctl.Setup:
    """The controller's Setup of the twin built from ``params`` (its true calibration and
    head), as a worker running the same twin would need it."""
    twin = Twin(params)
    twin.run_periods(20)
    return ground_truth_setup(twin)


def prepare_and_plan(
    link: WorkerLink,
    setup: ctl.Setup,
    *,
    plan_id: int = 1,
    start_in_contact: bool = False,
    params: ctl.ControllerParams | None = None,
    timeout_s: float = 5.0,
) -> None:
    """Send Prepare, then RequestPlan until the headband is tracked (module docstring).

    Raises:
        CommandRefused: the plan was refused for another reason, or still untracked after
            ``timeout_s``.
    """
    link.request(ipc.Prepare(setup, params or ctl.ControllerParams(), 1, 1, 1))
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            link.request(ipc.RequestPlan(plan_id, start_in_contact=start_in_contact))
            return
        except CommandRefused as exc:
            if "not tracked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.05)
