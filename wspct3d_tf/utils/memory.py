"""Process memory readings for benchmarks (Linux /proc; None elsewhere)."""

from __future__ import annotations

from pathlib import Path


def _status_mb(key: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def vm_hwm_mb() -> float | None:
    """Peak resident memory (VmHWM) of this process in MiB; None off Linux."""
    return _status_mb("VmHWM:")


def vm_rss_mb() -> float | None:
    """Current resident memory (VmRSS) in MiB; None off Linux."""
    return _status_mb("VmRSS:")


def reset_peak_memory() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0: write 5 to /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False
