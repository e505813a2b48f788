"""What a run's big tensors will take, checked against what the machine has before they are allocated.

A batched environment holds, per episode and candidate length scale, the GP's Cholesky rows
``[budget + 1, n]``; the replay buffer holds two observations per transition.  Both grow with
the grid's area (and the first with the budget, itself 30 % of the area), so a large grid or a
large batch can ask for more memory than there is.  Found at the first allocation, that is
torch's allocator message, or the kernel's OOM killer, after the start-up work; found here, it
is one line before any work (``ConfigError``), or, where the batch size does not change the
results (evaluation), a smaller batch.
"""

from __future__ import annotations

import os
from pathlib import Path

from gdm_edge.errors import ConfigError

GiB = 2**30
# what a run may plan to use of the memory available: the rest is left for the interpreter, the
# network, temporaries of a step and whatever else runs beside it
USABLE = 0.8
_share = 1  # processes of one run that plan their memory side by side (share_between)


def share_between(processes: int) -> None:
    """This process is one of ``processes`` that run a job's tasks side by side (gdm-experiment's
    local engine): each plans with its share of the memory, so two evaluations that each fit
    alone do not take the machine's memory twice over."""
    global _share
    _share = max(1, int(processes))


def _cgroup_free() -> int | None:
    """Room left under a cgroup v2 / v1 memory limit (a container's), or None where there is none."""
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            lim = Path(limit).read_text().strip()
            if lim == "max":
                return None
            return max(0, int(lim) - int(Path(usage).read_text().strip()))
        except (OSError, ValueError):
            continue
    return None


def available_bytes(device) -> int | None:
    """Memory a new allocation on ``device`` can have now, or None where it cannot be told."""
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        try:
            return int(torch.cuda.mem_get_info(dev)[0])
        except (RuntimeError, AssertionError):
            return None
    if dev.type != "cpu":
        return None
    free = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                free = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        pass
    if free is None:
        try:
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    room = _cgroup_free()
    return free if room is None else min(free, room)


def usable_bytes(device) -> int | None:
    free = available_bytes(device)
    return None if free is None else int(free * USABLE / _share)


def gib(n: float) -> str:
    return f"{n / GiB:.1f} GiB"


def require_memory(name: str, value: object, parts: dict[str, int], device, advice: str) -> None:
    """Refuse (ConfigError on ``name``) a run whose ``parts`` (what -> bytes) do not fit in the
    memory usable on ``device`` now; silent where the free memory cannot be told."""
    room = usable_bytes(device)
    need = sum(parts.values())
    if room is None or need <= room:
        return
    what = ", ".join(f"{k} {gib(v)}" for k, v in parts.items() if v >= GiB / 10) or gib(need)
    raise ConfigError(name, value, f"a run that fits in memory: it needs about {gib(need)} ({what}) and "
                      f"{gib(room)} can be used on {device} now; {advice}")
