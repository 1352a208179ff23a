"""What every benchmark's results record: the CPU kind that names the file, the code measured, the render size."""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import re
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Sequence

ROOT = Path(__file__).resolve().parent.parent

__all__ = ["cpu_kind", "source_state", "versions", "parse_size", "wait_for_load"]


def cpu_kind(cpu: dict) -> str:
    """A file-name slug of the CPU (``machine_record()["cpu"]``): the words of its model name before the first
    one with a digit, then its widest vector unit (``amx``, ``avx512``, ``avx2``), which the name does not tell.

    ``AMD EPYC`` with AVX2 only -> ``amd-epyc-avx2``, with AVX-512 -> ``amd-epyc-avx512``; ``Intel(R) Xeon(R)
    Platinum 8480+`` with AMX -> ``intel-xeon-platinum-amx``.
    """
    words = []
    for word in re.sub(r"\((r|tm)\)", " ", cpu["model"].lower()).split():
        if any(c.isdigit() for c in word) or word in ("cpu", "processor", "@"):
            break
        words.append(re.sub(r"[^a-z]+", "", word))
    name = "-".join(w for w in words if w)[:40] or "cpu"
    flags = set(cpu["flags"])
    units = (("amx", "amx_tile"), ("avx512", "avx512f"), ("avx2", "avx2"))
    unit = next((unit for unit, flag in units if flag in flags), None)
    return f"{name}-{unit}" if unit else name


def source_state(extra: Sequence[str] = ()) -> dict[str, object]:
    """The commit, whether the measured code differs from it, and a hash of the library's sources (and ``extra``
    paths relative to the repository): a long run may see the library edited while it goes on."""
    digest = hashlib.sha256()
    paths = [*sorted((ROOT / "seetrek_torch").rglob("*.py"))]
    for name in extra:
        target = ROOT / name
        paths += sorted(target.rglob("*")) if target.is_dir() else [target]
    for path in paths:
        if path.is_file():
            digest.update(path.relative_to(ROOT).as_posix().encode() + b"\0" + path.read_bytes())
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "seetrek_torch", *extra],
                           cwd=ROOT, capture_output=True, text=True)
    return {"commit": head.stdout.strip() or "unknown", "uncommitted_changes": bool(dirty.stdout.strip()),
            "sources_sha256": digest.hexdigest()[:16]}


def versions(packages: Sequence[str]) -> dict[str, str]:
    """Python, the machine, the CPU count, the installed version of each of ``packages`` and the detector file's name
    (which carries its graph revision)."""
    found = {"python": platform.python_version(), "machine": platform.machine(), "cpus": str(os.cpu_count())}
    for name in packages:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "missing"
    from seetrek_torch.semantics.detector_build import default_detector_path

    found["detector"] = default_detector_path().name
    return found


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> ``(H, W)``."""
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 640x480, got {text!r}") from None
    if width < 64 or height < 64 or width % 2 or height % 2:
        raise argparse.ArgumentTypeError(f"size must be even and at least 64x64, got {text!r}")
    return height, width


def wait_for_load(limit: float, max_wait_s: float = 300.0, poll_s: float = 10.0) -> tuple[tuple[float, ...], float]:
    """Wait (up to ``max_wait_s``) for a 1-minute load average of at most ``limit``: the machine may be shared.
    Returns the load averages then and the seconds waited."""
    began = time.perf_counter()
    load = os.getloadavg()
    while load[0] > limit and time.perf_counter() - began < max_wait_s:
        print(f"load average {load[0]:.2f} > {limit}: waiting", file=sys.stderr)
        time.sleep(poll_s)
        load = os.getloadavg()
    return load, round(time.perf_counter() - began, 1)
