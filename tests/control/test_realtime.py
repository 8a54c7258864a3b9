"""control.realtime: the kernel's preemption model from sysfs/procfs trees written here."""

from __future__ import annotations

import gzip
from pathlib import Path

import pytest

from control.realtime import kernel_preemption


def tree(
    root: Path,
    *,
    realtime: str | None = None,
    debugfs: str | None = None,
    config: str | None = None,
    cmdline: str = "console=ttyS0 quiet",
    version: str = "Linux version 6.1.0 #1 SMP",
) -> tuple[Path, Path]:
    sys_root, proc_root = root / "sys", root / "proc"
    (sys_root / "kernel").mkdir(parents=True)
    proc_root.mkdir()
    if realtime is not None:
        (sys_root / "kernel" / "realtime").write_text(realtime)
    if debugfs is not None:
        sched = sys_root / "kernel" / "debug" / "sched"
        sched.mkdir(parents=True)
        (sched / "preempt").write_text(debugfs)
    if config is not None:
        (proc_root / "config.gz").write_bytes(gzip.compress(config.encode()))
    (proc_root / "cmdline").write_text(cmdline)
    (proc_root / "version").write_text(version)
    return sys_root, proc_root


NONE_DYNAMIC = (
    "CONFIG_PREEMPT_BUILD=y\nCONFIG_PREEMPT_NONE=y\n# CONFIG_PREEMPT is not set\n"
    "CONFIG_PREEMPT_DYNAMIC=y\n"
)
"""This development VM's configuration (the lines that matter)."""


def test_a_preempt_rt_kernel_is_found_by_sys_kernel_realtime(tmp_path: Path) -> None:
    found = kernel_preemption(*tree(tmp_path, realtime="1\n", config=NONE_DYNAMIC))
    assert (found.model, found.good_enough) == ("rt", True)
    assert "overrun" not in found.describe()


def test_debugfs_names_the_current_dynamic_model(tmp_path: Path) -> None:
    found = kernel_preemption(*tree(tmp_path, debugfs="none voluntary (full) lazy\n"))
    assert (found.model, found.dynamic, found.good_enough) == ("full", True, True)


def test_the_development_vms_build_is_none_and_the_advice_says_how_to_boot(
    tmp_path: Path,
) -> None:
    found = kernel_preemption(*tree(tmp_path, config=NONE_DYNAMIC))
    assert (found.model, found.dynamic, found.good_enough) == ("none", True, False)
    text = found.describe()
    assert "wake milliseconds late" in text and "preempt=full" in text, text


def test_a_boot_override_wins_over_a_dynamic_builds_default(tmp_path: Path) -> None:
    paths = tree(tmp_path, config=NONE_DYNAMIC, cmdline="quiet preempt=full panic=1")
    assert kernel_preemption(*paths).model == "full"


def test_a_boot_override_is_ignored_when_the_build_is_not_dynamic(tmp_path: Path) -> None:
    fixed = "CONFIG_PREEMPT_VOLUNTARY=y\n"
    found = kernel_preemption(*tree(tmp_path, config=fixed, cmdline="preempt=full"))
    assert (found.model, found.dynamic) == ("voluntary", False)
    assert "built with PREEMPT" in found.describe()


@pytest.mark.parametrize(
    ("banner", "model"),
    [
        ("Linux version 6.6.0-rt #1 SMP PREEMPT_RT", "rt"),
        ("Linux version 6.1.0 #1 SMP PREEMPT", "full"),
        ("Linux version 6.18.44 #1 SMP PREEMPT_DYNAMIC @0", "unknown"),
        ("Linux version 5.10.0 #1 SMP", "unknown"),
    ],
)
def test_without_config_the_version_banner_is_read(tmp_path: Path, banner: str, model: str) -> None:
    assert kernel_preemption(*tree(tmp_path, version=banner)).model == model


def test_unreadable_or_corrupt_sources_give_unknown_never_an_error(tmp_path: Path) -> None:
    sys_root, proc_root = tree(tmp_path, debugfs="garbage", version="")
    (proc_root / "config.gz").write_bytes(b"not gzip")
    found = kernel_preemption(sys_root, proc_root)
    assert (found.model, found.good_enough) == ("unknown", False)
    assert kernel_preemption(tmp_path / "absent", tmp_path / "absent").model == "unknown"
