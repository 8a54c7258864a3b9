"""What the operating system's kernel promises a real-time control loop: its preemption model.

The worker's 2 ms loop sleeps between cycles (ur_rtde's ``waitPeriod``) and must wake within a
period or two. On a kernel built without preemption (``PREEMPT_NONE``, or ``voluntary``) a
SCHED_FIFO thread woken by its timer waits until the kernel work occupying that CPU reaches a
preemption point, which can take milliseconds. ``full`` preemption makes such waits short;
PREEMPT_RT bounds them. (The model is one cause of late wake-ups, not the only one: on the
development VM, PREEMPT_NONE with virtual CPUs that halt when idle, a bare
``time.sleep(1.5 ms)`` at SCHED_FIFO overshot by more than 4 ms a few times a minute, and the
supervisor's loop-overrun check, 3 periods, SAFETY.md req 7, then stops the session;
docs/ur-emulator.md has the measurements.)

:func:`kernel_preemption` finds the model, in this order: ``/sys/kernel/realtime`` (``1`` on a
PREEMPT_RT kernel), ``/sys/kernel/debug/sched/preempt`` (the dynamic model, current one in
parentheses; root and debugfs only), a ``preempt=`` on the kernel command line, the build
configuration in ``/proc/config.gz``, and the ``/proc/version`` banner. Nothing here changes
the system.
"""

from __future__ import annotations

import gzip
import re
from dataclasses import dataclass
from pathlib import Path

MODELS = ("none", "voluntary", "full", "lazy", "rt")
"""Preemption models, from the least to the most responsive ("lazy": full preemption that
defers it for normal tasks; "rt": PREEMPT_RT)."""
GOOD_ENOUGH = frozenset({"full", "lazy", "rt"})
"""Models under which a woken real-time thread preempts kernel work of normal tasks."""

_CONFIG = {
    "CONFIG_PREEMPT_RT": "rt",
    "CONFIG_PREEMPT_LAZY": "lazy",
    "CONFIG_PREEMPT": "full",
    "CONFIG_PREEMPT_VOLUNTARY": "voluntary",
    "CONFIG_PREEMPT_NONE": "none",
}
_CMDLINE = re.compile(r"(?:^|\s)preempt=(none|voluntary|full|lazy)(?:\s|$)")
_BANNER = re.compile(r"\b(PREEMPT_RT|PREEMPT_DYNAMIC|PREEMPT_LAZY|PREEMPT)\b")


@dataclass(frozen=True)
class Preemption:
    """The kernel's preemption model.

    Attributes:
        model: one of :data:`MODELS`, or "unknown".
        source: where it was read (a path, with what it said).
        dynamic: the model can be changed at boot (``preempt=``) or at run time.
    """

    model: str
    source: str
    dynamic: bool

    @property
    def good_enough(self) -> bool:
        """A woken real-time thread preempts kernel work of other tasks (full, lazy, rt)."""
        return self.model in GOOD_ENOUGH

    def describe(self) -> str:
        """One line for the log: the model, where it came from, and what it means here."""
        if self.good_enough:
            return f"kernel preemption '{self.model}' ({self.source})"
        advice = (
            "boot with preempt=full or use a PREEMPT_RT kernel"
            if self.dynamic
            else "use a kernel built with PREEMPT (full) or PREEMPT_RT"
        )
        return (
            f"kernel preemption '{self.model}' ({self.source}): a sleeping real-time thread "
            "can wake milliseconds late, and the 2 ms loop's overrun check (3 periods) will "
            f"stop sessions now and then; {advice} (docs/deploy.md)"
        )


def _read(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None


def _from_debugfs(text: str) -> str | None:
    """``none voluntary (full) lazy`` -> "full" (the current model is in parentheses)."""
    match = re.search(r"\((\w+)\)", text)
    return match.group(1) if match and match.group(1) in MODELS else None


def _from_config(text: str) -> tuple[str, bool] | None:
    """The model a kernel build configuration selects, and whether it is dynamic."""
    enabled = {
        line.split("=", 1)[0]
        for line in text.splitlines()
        if line.startswith("CONFIG_") and line.rstrip().endswith("=y")
    }
    dynamic = "CONFIG_PREEMPT_DYNAMIC" in enabled
    for option, model in _CONFIG.items():
        if option in enabled:
            return model, dynamic
    return None


def kernel_preemption(sys_root: Path = Path("/sys"), proc_root: Path = Path("/proc")) -> Preemption:
    """The running kernel's preemption model (module docstring for the order of sources).

    Args:
        sys_root, proc_root: where sysfs and procfs are mounted (tests pass a directory tree).

    Returns:
        The model; "unknown" when no source says (never raises).
    """
    realtime = _read(sys_root / "kernel" / "realtime")
    if realtime is not None and realtime.strip() == "1":
        return Preemption("rt", f"{sys_root}/kernel/realtime = 1", dynamic=False)
    debugfs = sys_root / "kernel" / "debug" / "sched" / "preempt"
    text = _read(debugfs)
    if text is not None and (model := _from_debugfs(text)) is not None:
        return Preemption(model, f"{debugfs}: {text.strip()}", dynamic=True)
    config: tuple[str, bool] | None = None
    config_path = proc_root / "config.gz"
    try:
        config = _from_config(gzip.decompress(config_path.read_bytes()).decode("utf-8", "replace"))
    except (OSError, EOFError, gzip.BadGzipFile):
        config = None
    cmdline = _read(proc_root / "cmdline") or ""
    boot = _CMDLINE.search(cmdline)
    if boot is not None and (config is None or config[1]):
        return Preemption(boot.group(1), f"{proc_root}/cmdline: preempt={boot.group(1)}", True)
    if config is not None:
        model, dynamic = config
        kind = "dynamic, the build's default" if dynamic else "fixed at build"
        return Preemption(model, f"{config_path} ({kind})", dynamic)
    banner = _read(proc_root / "version") or ""
    tags = set(_BANNER.findall(banner))
    if "PREEMPT_RT" in tags:
        return Preemption("rt", f"{proc_root}/version says PREEMPT_RT", dynamic=False)
    if "PREEMPT_DYNAMIC" in tags:
        return Preemption(
            "unknown", f"{proc_root}/version says PREEMPT_DYNAMIC (model not readable)", True
        )
    if "PREEMPT" in tags or "PREEMPT_LAZY" in tags:
        return Preemption("full", f"{proc_root}/version says PREEMPT", dynamic=False)
    return Preemption("unknown", "no readable source", dynamic=False)
