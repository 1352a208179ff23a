"""What this CPU computes fast: its vector features, and the kernels chosen from them.

The machines this library runs on differ in what they do natively: an AMD EPYC with AVX2 only multiplies
bfloat16 matrices through emulation (512x512x256: 18.6 ms against 1.7 ms in float32), an Intel CPU with
AMX or AVX-512 BF16 does it faster than float32. Kernels whose speed depends on that are chosen here, once,
from the CPU's flags; every choice gives the same results (tested), only the time differs.

``SEETREK_CPU_KERNELS=avx2`` forces the choices an AVX2-only CPU gets, so both paths can be measured on a
CPU that has more. (torch's and oneDNN's own kernels follow their switches, ``ATEN_CPU_CAPABILITY=avx2``
and ``ONEDNN_MAX_CPU_ISA=AVX2``, set before torch starts; onnxruntime has none and always uses what the
CPU has.)
"""

from __future__ import annotations

import dataclasses
import functools
import os
import platform
from dataclasses import dataclass

import torch

from ..errors import ConfigError

__all__ = ["KERNELS_ENV", "VECTOR_FLAGS", "CpuInfo", "cpu_info", "kernel_mode", "matcher_dtype", "kernel_choices", "machine_record"]

KERNELS_ENV = "SEETREK_CPU_KERNELS"
_KERNEL_MODES = ("auto", "avx2")
# the flags that decide kernels or explain their speed, as /proc/cpuinfo spells them
VECTOR_FLAGS = ("avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16",
                "amx_tile", "amx_bf16", "amx_int8")
_NATIVE_BF16 = ("avx512_bf16", "amx_bf16")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU's model name, its family and model numbers (as ``lscpu`` gives them; None where unknown), the
    cores this process may use, and which of :data:`VECTOR_FLAGS` it has.

    The name alone does not tell CPUs apart: under KVM an AVX2-only AMD EPYC (family 25, model 1) and one with
    AVX-512 (family 25, model 17) are both ``AMD EPYC``.
    """

    model: str
    family: int | None
    model_number: int | None
    cores: int
    flags: tuple[str, ...]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@functools.lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """This CPU's model name and numbers, usable cores and vector flags (from ``/proc/cpuinfo`` where there is one)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as file:
            for line in file:  # the first processor's block is enough: its "flags" line ends what is read
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
                if key.strip() == "flags":
                    break
    except OSError:
        pass
    flags = set(fields.get("flags", "").split())
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return CpuInfo(model=fields.get("model name") or platform.processor() or platform.machine(),
                   family=_number(fields.get("cpu family")), model_number=_number(fields.get("model")),
                   cores=cores, flags=tuple(flag for flag in VECTOR_FLAGS if flag in flags))


def _number(value: str | None) -> int | None:
    return int(value) if value is not None and value.isdigit() else None


def kernel_mode() -> str:
    """``$SEETREK_CPU_KERNELS``: ``"auto"`` (the default: kernels for this CPU) or ``"avx2"``."""
    mode = os.environ.get(KERNELS_ENV, "auto").strip().lower() or "auto"
    if mode not in _KERNEL_MODES:
        raise ConfigError(f"{KERNELS_ENV}={mode!r}: must be one of {_KERNEL_MODES}")
    return mode


def matcher_dtype() -> torch.dtype:
    """The dtype of the descriptor product in :func:`seetrek_torch.geometry.matching.match_features`.

    +-1 descriptors give even integer products of at most 256 in size, exact in bfloat16 and float32
    alike, so the matches are the same either way. bfloat16 where the CPU multiplies it natively (AMX or
    AVX-512 BF16: ~1.5 against ~1.9 ms for 700 x 700), float32 everywhere else (emulated bfloat16 is
    ten times slower).
    """
    if kernel_mode() == "avx2":
        return torch.float32
    return torch.bfloat16 if any(flag in cpu_info().flags for flag in _NATIVE_BF16) else torch.float32


def kernel_choices() -> dict:
    """What was chosen for this CPU, for benchmark records: the mode and each kernel's choice."""
    return {"mode": kernel_mode(), "matcher_dtype": str(matcher_dtype()).removeprefix("torch."),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


def machine_record() -> dict:
    """The CPU and the kernels chosen for it, as every benchmark result records them."""
    return {"cpu": cpu_info().to_dict(), "kernels": kernel_choices()}
