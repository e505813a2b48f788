"""Where a training ran: the facts that decide its floating-point trajectory.

A seed reproduces a training bit for bit only on the same CPU model, with the same torch
and the same number of torch threads (oneDNN picks kernels by CPU and splits work by
thread: seed 0 of fast.toml kept episode 2624 with 1 thread, 2016 with 2, and 2816 on
another CPU; docs/training.md, "Seeds").  ``model.pt`` and the training checkpoint
record one :func:`host_info` per host a run trained on, and a resume elsewhere says so.

The CPU's model name does not fix the kernels: "AMD EPYC" names a Zen 3 (AVX2) and a Zen 4
(AVX-512) machine alike, and torch, MKL and oneDNN pick their kernels by instruction set, so the
two round differently from the first update on.  :func:`cpu_isa` records what they were allowed
(docs/training.md, "Seeds", says how to pin an AVX-512 machine to a run made on AVX2).
"""

from __future__ import annotations

import os
import platform

NOT_RECORDED = "not recorded"  # the cpu of the first stretch of a run resumed from an older checkpoint
# the fields that must match for a resumed run to continue an uncut one bit for bit
TRAJECTORY_FIELDS = ("cpu", "cpu_isa", "machine", "torch", "threads", "device")
#: fields a host record from older code may lack: compared only where both records have them
LATER_FIELDS = frozenset({"cpu_isa"})
#: environment variables that cap the instruction set of torch's CPU kernels (ATen reads
#: ATEN_CPU_CAPABILITY, which get_cpu_capability reports; MKL and oneDNN read the others)
ISA_PINS = ("MKL_ENABLE_INSTRUCTIONS", "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")


def cpu_name() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo; elsewhere what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Hardware", "Processor") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def cpu_isa() -> str:
    """The instruction set torch's CPU kernels use (``"AVX512"``, ``"AVX2"``, …), with any MKL or
    oneDNN cap set in the environment: ``"AVX2 (MKL_ENABLE_INSTRUCTIONS=AVX2, ONEDNN_MAX_CPU_ISA=AVX2)"``."""
    import torch

    try:
        isa = str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):  # a torch without it
        isa = "unknown"
    pins = [f"{k}={os.environ[k]}" for k in ISA_PINS if os.environ.get(k)]
    return f"{isa} ({', '.join(pins)})" if pins else isa


def host_info(threads: int, device="cpu") -> dict:
    """Plain data (``torch.load(weights_only=True)`` reads it) naming this host and torch setup."""
    import numpy as np
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        dev = f"cuda:{torch.cuda.get_device_name(device)}"
    else:
        dev = device.type
    return {
        "cpu": cpu_name(),
        "cpu_isa": cpu_isa(),
        "cores": os.cpu_count() or 0,
        "machine": platform.machine(),
        "system": platform.system(),
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "numpy": str(np.__version__),
        "threads": int(threads),
        "device": dev,
    }


def trajectory_differences(before: dict, now: dict) -> list[str]:
    """``["threads 1 -> 2", ...]``: the :data:`TRAJECTORY_FIELDS` on which two hosts differ (one of
    :data:`LATER_FIELDS` only where both records have it: older code did not know it)."""
    return [f"{k} {before.get(k)!s} -> {now.get(k)!s}" for k in TRAJECTORY_FIELDS
            if before.get(k) != now.get(k) and not (k in LATER_FIELDS and (k not in before or k not in now))]
